"""Plausibility of the starting state, checked before any integration: impossible starts
(a unit mistake, a preload that climbs by itself, a centre of mass ahead of the wheel) are
refused with one line naming the likely cause; doubtful ones run with a warning kept in the
result's metadata. The closed forms are checked against the equilibrium the integrator
starts from."""

from __future__ import annotations

import numpy as np
import pytest

import ndsweep
from ndsweep.cli import main
from ndsweep.model.equilibrium import equilibrium
from ndsweep.model.plausibility import check_start, corner_compression, floor_compression
from ndsweep.study.store import parts_dir

from .helpers import GOOD, PAPER_CART, one_line_error, toml


@pytest.mark.parametrize("K", [146.0, 1e3, 1e4])
@pytest.mark.parametrize("h", [0.00842, 0.016, 0.03])
def test_closed_forms_match_the_starting_equilibrium(cart, K, h):
    p = ndsweep.to_groups(cart, h).replace(K=K)
    r = float(p.r)
    q0, _ = equilibrium(p, 0.0)  # unloaded: c = 0, the wheel sunk into the floor
    delta = (float(p.e) - (r - float(q0[1])) * np.sin(float(q0[0]))) / r
    assert float(floor_compression(p.h_r, p.b_r, p.cx_b, p.K_v)) == pytest.approx(delta, rel=1e-2)
    q, _ = equilibrium(p, float(p.preload_mgb))  # under the preload, pressed into the corner
    c0 = float(q[1]) / r
    assert float(corner_compression(p.h_r, p.b_r, p.K, p.preload_mgb)) == pytest.approx(c0, rel=0.1)


@pytest.mark.parametrize(
    "change, needle",
    [
        ({"mass": 20640.0}, "compressed to 1435 % of its radius on the floor: mass 20640 kg"),
        ({"k_vertical": 105.0}, "k_vertical 105 N/m in the wrong unit?"),
        ({"k_radial": 20.0}, "at the corner under the preload"),
        ({"preload": 7.3}, "the preload (7.3 N m) is at or above the rigid static torque"),
        ({"cm_behind": -0.05}, "the centre of mass lies ahead of the front wheel"),
    ],
)
def test_impossible_starts_are_refused(tmp_path, capsys, change, needle):
    f = tmp_path / "cart.toml"
    f.write_text(toml({**GOOD, **change}))
    assert main(["torque", "--cart", str(f), "--step-height", "0.016"]) == 2
    err = capsys.readouterr().err
    assert one_line_error(err) and "impossible starting state" in err and needle in err, err
    # a study on that cart is refused before anything is computed
    study = tmp_path / "s.toml"
    study.write_text(f'kind = "min_torque"\n[base]\ncart = "{f}"\nstep_height = 0.016\n')
    out = tmp_path / "r.parquet"
    assert main(["run", str(study), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert one_line_error(err) and needle in err, err
    assert not out.exists() and not parts_dir(out).exists()


def test_the_paper_cart_and_every_shipped_study_are_plausible(cart):
    from .helpers import ROOT

    for h in (0.00842, 0.016):
        assert check_start(ndsweep.to_groups(cart, h).as_dict(), units=cart.units) == []
    for f in sorted((ROOT / "studies").glob("*.toml")):
        if f.name != "paper_cart.toml":
            assert ndsweep.load_study(f).check_start() == [], f


def test_impossible_points_of_a_grid_are_counted(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(
        f'kind = "min_torque"\n[base]\ncart = "{PAPER_CART}"\nstep_height = 0.016\n'
        "[grid]\nK_v = [250.0, 0.5, 0.2]\n"
    )
    with pytest.raises(ndsweep.UserError) as err:
        ndsweep.run_study(f, progress=False)
    msg = str(err.value)
    assert "2 of 3 points; the first" in msg and "k_vertical" in msg, msg


def test_doubtful_start_runs_with_a_warning_in_the_metadata(tmp_path, capsys):
    """A step at 0.95 r is outside the range the model is meant for: the run goes on, the
    warning is printed once and kept in the result."""
    f = tmp_path / "s.toml"
    f.write_text(
        f'kind = "climb_map"\n[base]\ncart = "{PAPER_CART}"\n[grid]\n'
        "h_r = [0.1, 0.2, 0.95]\nT_ratio = [1.2]\n[solver]\nhorizon_s = 3.0\n"
        "[run]\nchunk_size = 4\n"
    )
    out = tmp_path / "r.parquet"
    assert main(["run", str(f), "--out", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert err.count("ndsweep: warning:") == 1 and "h_r = 0.95 lies outside" in err, err
    meta = ndsweep.load(out).attrs["ndsweep"]
    assert len(meta["warnings"]) == 1 and "h_r = 0.95" in meta["warnings"][0]
    assert "(1 of 3 points; the first)" in meta["warnings"][0]


def test_findings_merge_across_blocks(tmp_path):
    """The grid is checked block by block; one check's findings merge into one line with
    the total count, whatever the values in each block."""
    f = tmp_path / "s.toml"
    f.write_text(
        f'kind = "min_torque"\n[base]\ncart = "{PAPER_CART}"\n[grid]\n'
        "h_r = [0.92, 0.95, 0.97, 0.3]\nK = [100.0, 146.0, 200.0]\n"
    )
    study = ndsweep.load_study(f)
    for block in (2, 5, 1000):
        lines = study.check_start(block=block)
        assert len(lines) == 1, lines
        assert "h_r = 0.92 lies outside" in lines[0] and "(9 of 12 points" in lines[0], lines
