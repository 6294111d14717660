"""The discrepancy workflow: measured-data validation, calibration, and discovery run blind
on synthetic campaigns with one hidden effect (or none)."""

import json

import numpy as np
import pytest

import ndsweep
from ndsweep.calibration.figures import plot_before_after
from ndsweep.calibration.synthetic import synthetic_campaign
from ndsweep.cli import main
from ndsweep.model.effects import EFFECTS

from .helpers import PAPER_CART, ROOT, assert_png, one_line_error

TABLE2 = ROOT / "studies" / "data" / "table2.csv"
GOOD = (
    "step_height_m,input,ramp_rate_Nm_s,torque_Nm,torque_sd_Nm\n"
    "0.008,step,,2.7,0.05\n0.016,ramp,1.0,4.5,0.1\n"
)


def _calibrate(data, out):
    """`ndsweep calibrate DATA` of k_vertical on the paper's cart."""
    args = ["calibrate", str(data), "--cart", str(PAPER_CART), "--free", "k_vertical"]
    return main([*args, "--out", str(out)])


@pytest.mark.parametrize(
    "text, needle",
    [
        ("step_height_m,input,torque_sd_Nm\n0.008,step,0.05\n", "missing column 'torque_Nm'"),
        (GOOD.replace("torque_sd_Nm", "torque_sd"), "unknown column 'torque_sd'"),
        (GOOD.replace("2.7", "abc"), "not a finite number: 'abc' (row 1, column 'torque_Nm')"),
        (
            GOOD.replace("0.05", "-0.05"),
            "row 1, column 'torque_sd_Nm' = -0.05: expected a number > 0 [N m]",
        ),
        (
            GOOD.replace(",ramp,", ",staircase,"),
            "column 'input' = 'staircase': expected one of 'step', 'ramp'",
        ),
        (GOOD.replace("0.016,ramp,1.0", "0.016,ramp,"), "needs a positive 'ramp_rate_Nm_s'"),
        (GOOD.replace("0.016,", "0.09,"), "must be less than wheel_radius"),
    ],
)
def test_bad_data_one_line_exit_2(tmp_path, capsys, text, needle):
    f = tmp_path / "d.csv"
    f.write_text(text)
    rc = _calibrate(f, tmp_path / "c.toml")
    err = capsys.readouterr().err.strip()
    assert rc == 2 and one_line_error(err) and needle in err, err


@pytest.mark.parametrize(
    "args, needle",
    [
        (["discover", "--effects", "drivetrain_friction,gremlins"], "unknown effect 'gremlins'"),
        (
            ["calibrate", "--free", "k_vertical,k_radial,damping"],
            "fewer data rows (2) than free parameters (3",
        ),
        (["calibrate", "--free", "k_vertcal"], "'k_vertcal' is not a cart key"),
        (
            ["discover", "--free", "k_vertical,k_radial"],
            "fewer data rows (2) than the free parameters",
        ),
    ],
)
def test_bad_arguments_one_line_exit_2(tmp_path, capsys, args, needle):
    f = tmp_path / "d.csv"
    f.write_text(GOOD)
    cmd, *rest = args
    rc = main([cmd, str(f), "--cart", str(PAPER_CART), *rest, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and one_line_error(err) and needle in err, err


def test_table2_file_is_the_paper(cart):
    rows = ndsweep.read_measurements(TABLE2, cart)
    assert list(rows.torque_Nm) == [2.67, 3.23, 3.89, 5.07]
    assert list(rows.torque_sd_Nm) == [0.05, 0.13, 0.06, 0.17]


def test_calibrate_recovers_k_vertical(tmp_path, capsys, cart):
    """A campaign made with k_v = 2x the cart's: calibrating k_v from the cart's value
    finds it again within its uncertainty, and writes a loadable cart with the sigma."""
    true_kv = 2.0 * cart.k_vertical
    df, _ = synthetic_campaign(
        cart.replace(k_vertical=true_kv), None, seed=11, rates=(2.0,), heights_r=(0.05, 0.12, 0.3)
    )
    f = tmp_path / "kv.csv"
    df.to_csv(f, index=False)
    out = tmp_path / "fit.toml"
    assert _calibrate(f, out) == 0
    fitted = ndsweep.load_cart(out)
    text = out.read_text()
    assert "k_vertical" in text and "+-" in text and "(1 sigma)" in text
    sigma = float(text.split("k_vertical = ")[1].split("+-")[1].split()[0])
    assert abs(fitted.k_vertical - true_kv) < max(3 * sigma, 0.15 * true_kv)


CASES = ["none", *EFFECTS]


@pytest.mark.parametrize("hidden", CASES)
def test_discover_names_the_hidden_effect(tmp_path, cart, hidden):
    """Blind: a campaign with one effect at a random realistic magnitude (or none); the
    workflow must name it, and shrink the gap to the noise."""
    seed = 100 + CASES.index(hidden)
    if hidden == "corner_slip":  # slip needs the wheel's spin inertia (the paper wheel's)
        cart = cart.replace(wheel_inertia=8e-4)
    df, truth = synthetic_campaign(cart, None if hidden == "none" else hidden, seed=seed)
    f = tmp_path / "campaign.csv"
    df.to_csv(f, index=False)  # the truth stays here; discover sees only the file
    if hidden == "motor_lag":  # one case through the command line, with its files
        out = tmp_path / "out"
        assert main(["discover", str(f), "--cart", str(PAPER_CART), "--out", str(out)]) == 0
        rep = json.loads((out / "report.json").read_text())
        assert (out / "report.md").read_text().startswith("# ndsweep discover")
        assert_png(out / "before_after.png", (11, 4.2))
        fig = plot_before_after(rep, tmp_path / "again.png", "again")
        before, after = fig.axes[1].containers  # the bars: z before and after, row by row
        assert [b.get_height() for b in before] == [r["z_before"] for r in rep["rows"]]
        assert [b.get_height() for b in after] == [r["z_after"] for r in rep["rows"]]
        aug = ndsweep.load_cart(out / "cart_augmented.toml")
        assert aug.motor_lag == pytest.approx(truth["motor_lag"], rel=0.25)
    else:
        report = ndsweep.discover(ndsweep.read_measurements(f, cart), cart)
        assert isinstance(report, ndsweep.DiscoveryReport)
        rep = report.to_dict()
    for key in (
        "named_effect",
        "gap_before",
        "gap_after",
        "gap_before_cv",
        "gap_after_cv",
        "candidates",
    ):
        assert key in rep
    assert rep["named_effect"] == hidden, rep["reason"]
    if hidden != "none":
        assert rep["gap_after"] <= 1.5 and rep["gap_after"] <= rep["gap_before"] / 3
        best = next(c for c in rep["candidates"] if c["name"] == hidden)
        key = EFFECTS[hidden].key
        fitted = best["parameters"][key]
        assert abs(fitted["value"] - truth[key]) < 4 * fitted["sigma"] + 0.1 * truth[key]
    else:
        assert rep["gap_before"] < 1.6
    assert np.isfinite(rep["gap_before_cv"])
