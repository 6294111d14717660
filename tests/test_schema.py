"""Typed validation of cart, study and data files (pydantic schemas): every wrong type,
non-finite number, reinterpreted value or out-of-range count is refused with one line
naming the file, the key, the value and what was expected; the README's file reference is
the schemas' own."""

from __future__ import annotations

import dataclasses
import re

import pytest

import ndsweep
from ndsweep.calibration.data import DATA_SCHEMA
from ndsweep.cli import file_reference, main
from ndsweep.engine.settings import SolverSettings, ThresholdSettings
from ndsweep.model.cart import CART_SCHEMA, OPTIONAL_DEFAULTS, Cart
from ndsweep.model.groups import GROUP_NAMES, GROUP_SCHEMA, OPTIONAL_GROUPS
from ndsweep.schema import REQUIRED, Range
from ndsweep.study.schemas import SOLVER_SCHEMA

from .helpers import GOOD, PAPER_CART, ROOT, one_line_error, toml

STUDY = """kind = "min_torque"
[base.groups]
h_r = 0.2
b_r = 6.46
cx_b = 0.45
cy_b = 0.52
K = 146.0
K_v = 250.0
D = 2.1
I_mb2 = 0.26
preload_mgb = 0.0076
[grid]
K = [100, 200]
"""


#: Four axes of 65536 points: 2 x 2^64 points, more than an int64 holds.
HUGE = (
    "\n".join(f"{g} = {{linspace = [0.1, 0.2, 65536]}}" for g in ("K", "K_v", "I_mb2", "cy_b"))
    + "\nD = [1.0, 2.0]"
)


def _table(text: str, table: str, line: str) -> str:
    """The study text with `line` in `[table]` (made if missing; replacing the key's line)."""
    key = line.split("=")[0].strip()
    text = re.sub(rf"^{key} = .*\n", "", text, flags=re.M) if table == "base.groups" else text
    if f"[{table}]\n" in text:
        return text.replace(f"[{table}]\n", f"[{table}]\n{line}\n")
    return text + f"[{table}]\n{line}\n"


@pytest.mark.parametrize(
    "table, line, needle",
    [
        ("base.groups", "K_v = nan", "[base.groups] group 'K_v' = nan: expected a number > 0"),
        ("base.groups", "K_v = inf", "group 'K_v' = inf: expected a number > 0"),
        ("base.groups", "D = -inf", "group 'D' = -inf: expected a number >= 0"),
        ("base.groups", "mu_corner = nan", "'mu_corner' = nan: expected a number > 0 or inf"),
        ("base.groups", 'lag = "0.1"', "group 'lag' = '0.1': expected a number >= 0"),
        ("base.groups", "stiffening = true", "group 'stiffening' = True: expected a number"),
        ("solver", 'rtol = "1e-6"', "[solver] key 'rtol' = '1e-6': expected a number in (0, 1)"),
        ("solver", 'energy_stop = "no"', "key 'energy_stop' = 'no': expected true or false"),
        ("solver", "energy_stop = 0", "key 'energy_stop' = 0: expected true or false"),
        ("solver", "horizon = true", "key 'horizon' = True: expected a number > 0"),
        ("solver", "max_steps = 0", "key 'max_steps' = 0: expected a positive integer"),
        ("solver", "max_steps = 2e4", "key 'max_steps' = 20000.0: expected a positive integer"),
        ("solver", "max_switches = -3", "key 'max_switches' = -3: expected a positive integer"),
        ("solver", "chunk_steps = true", "key 'chunk_steps' = True: expected a positive integer"),
        ("solver", "atol = 0.0", "key 'atol' = 0.0: expected a number > 0"),
        ("solver", "dtmax_fraction = 2.0", "'dtmax_fraction' = 2.0: expected a number in (0, 1]"),
        ("solver", 'contact = "sliding"', "'contact' = 'sliding': expected one of 'rolling'"),
        ("solver", "event_tol = 1e-10", "event_tol (1e-10) must be less than contact_hysteresis"),
        ("solver", "tol = 1.5", "key 'tol' = 1.5: expected a number in (0, 1)"),
        ("solver", "bracket = 1", "key 'bracket' = 1: expected a number > 1"),
        ("solver", "clamp_floor = 1", "key 'clamp_floor' = 1: expected true or false"),
        (
            "run",
            "chunk_size = 2.0",
            "[run] key 'chunk_size' = 2.0: expected an integer in [1, 1e+06]",
        ),
        ("run", "max_points = 0", "key 'max_points' = 0: expected a positive integer"),
        ("plot", 'style = "pie"', "[plot] key 'style' = 'pie': expected one of 'curves', 'map'"),
        ("input", 'type = "pulse"', "[input] key 'type' = 'pulse': expected one of 'step'"),
        ("input", "ramp_rate = -1.0", "key 'ramp_rate' = -1.0: expected a number > 0"),
        ("base", "clamp_floor = 1", "[base] key 'clamp_floor' = 1: expected true or false"),
    ],
)
def test_bad_study_value_is_one_line(tmp_path, table, line, needle):
    f = tmp_path / "s.toml"
    f.write_text(_table(STUDY, table, line))
    with pytest.raises(ndsweep.UserError) as err:
        ndsweep.load_study(f)
    msg = str(err.value)
    assert msg.startswith(str(f)) and needle in msg and "\n" not in msg, msg


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda t: t.replace('kind = "min_torque"', "kind = 3"), "key 'kind' = 3: expected one of"),
        (lambda t: 'title = 5\n' + t, "key 'title' = 5: expected text"),
        (lambda t: t.replace("K = [100, 200]", "K = {linspace = [1, 2, 3.0]}"), "count]"),
        (lambda t: t.replace("K = [100, 200]", "K = [100, nan]"), "nan is not a finite number"),
        (lambda t: t.replace("K = [100, 200]", "K = [100, true]"), "True is not a finite number"),
        (lambda t: t.replace("K = [100, 200]", "h_r = [0.2, inf]"), "inf is not a finite number"),
        (lambda t: t.replace("[base.groups]", "base = 3\n[x]"), "key 'base' = 3: expected a table"),
        (lambda t: t + '[input]\ntype = ["step", "step"]\n', "lists an input twice"),
        (lambda t: t.replace("K = [100, 200]", HUGE), "the grid has 3.69e+19 points"),
        (lambda t: t.replace("K = [100, 200]", "K = {linspace = [1, 2, 10000000000]}"), "1e+10"),
        (lambda t: t + "[run]\nchunk_size = 2000000\n", "expected an integer in [1, 1e+06]"),
    ],
)  # fmt: skip
def test_bad_study_shapes_are_one_line(tmp_path, edit, needle):
    f = tmp_path / "s.toml"
    f.write_text(edit(STUDY))
    with pytest.raises(ndsweep.UserError) as err:
        ndsweep.load_study(f)
    assert needle in str(err.value), err.value


def test_a_bad_value_through_the_cli(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(_table(STUDY, "solver", 'rtol = "1e-6"'))
    assert main(["run", str(f), "--out", str(tmp_path / "r.parquet"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert one_line_error(err) and str(f) in err and "'rtol' = '1e-6'" in err, err


@pytest.mark.parametrize(
    "key, value, needle",
    [
        ("mass", "nan", "cart key 'mass' = nan: expected a number > 0 [kg]"),
        ("mass", '"20.64"', "cart key 'mass' = '20.64': expected a number > 0 [kg]"),
        ("damping", "true", "cart key 'damping' = True: expected a number >= 0 [N s/m]"),
        ("k_radial", "inf", "cart key 'k_radial' = inf: expected a number > 0 [N/m]"),
        ("wheel_inertia", "-1e-3", "'wheel_inertia' = -0.001: expected a number >= 0 [kg m^2]"),
        ("corner_friction", "nan", "'corner_friction' = nan: expected a number > 0 or inf"),
        ("floor_friction", "inf", "'floor_friction' = inf: expected a number >= 0"),
        ("drive_efficiency", "1.2", "'drive_efficiency' = 1.2: expected a number in (0, 1]"),
        ("motor_lag", "-0.1", "'motor_lag' = -0.1: expected a number >= 0 [s]"),
        ("name", "3", "cart key 'name' = 3: expected text"),
    ],
)
def test_bad_cart_value_is_one_line(tmp_path, key, value, needle):
    f = tmp_path / "cart.toml"
    f.write_text(toml({k: v for k, v in GOOD.items() if k != key}) + f"\n{key} = {value}\n")
    with pytest.raises(ndsweep.UserError) as err:
        ndsweep.load_cart(f)
    msg = str(err.value)
    assert msg.startswith(str(f)) and needle in msg, msg


DATA = "step_height_m,input,ramp_rate_Nm_s,torque_Nm,torque_sd_Nm\n"


@pytest.mark.parametrize(
    "rows, needle",
    [
        ("0.008,step,,2.7,nan\n", "not a finite number: 'nan' (row 1, column 'torque_sd_Nm')"),
        ("0.008,step,,NA,0.05\n", "not a finite number: 'NA' (row 1, column 'torque_Nm')"),
        ("0.008,step,,inf,0.05\n", "not a finite number: 'inf' (row 1, column 'torque_Nm')"),
        ("0.008,step,,-2.7,0.05\n", "row 1, column 'torque_Nm' = -2.7: expected a number > 0"),
        ("0.008,step,,2.7,0.05\n0.016,pulse,,3.9,0.05\n", "row 2, column 'input' = 'pulse'"),
        ("0.008,step,,,0.05\n", "row 1, column 'torque_Nm' is blank (expected a number > 0"),
        ("0.008,step,,2.7 Nm,0.05\n", "'2.7 Nm' (row 1, column 'torque_Nm')"),
        (
            "0.008,step,,x,0.05\n0.016,step,,3.9,y\nz,step,,3.9,0.05\n",
            "'x' (row 1, column 'torque_Nm'), 'y' (row 2, column 'torque_sd_Nm'), "
            "'z' (row 3, column 'step_height_m')",
        ),
        ("0.008,,,2.7,0.05\n", "row 1, column 'input' is blank"),
    ],
)
def test_bad_data_value_is_one_line(tmp_path, rows, needle):
    f = tmp_path / "d.csv"
    f.write_text(DATA + rows)
    with pytest.raises(ndsweep.UserError) as err:
        ndsweep.read_measurements(f, PAPER_CART)
    msg = str(err.value)
    assert msg.startswith(str(f)) and needle in msg and "\n" not in msg, msg


@pytest.mark.parametrize("sep, name", [(";", "semicolons"), ("\t", "tabs"), ("|", "bars")])
def test_wrong_separator_gets_a_hint(tmp_path, capsys, sep, name):
    f = tmp_path / "d.csv"
    f.write_text((DATA + "0.008,step,,2.7,0.05\n").replace(",", sep))
    code = main(["calibrate", str(f), "--cart", str(PAPER_CART), "--free", "k_vertical"]
                + ["--out", str(tmp_path / "c.toml")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and one_line_error(err) and f"looks separated by {name}" in err, err


def test_duplicated_rows_are_named_and_counted(tmp_path):
    f = tmp_path / "d.csv"
    rows = ["0.008,step,,2.7,0.05", "0.016,step,,3.9,0.05", "0.008,step,,2.7,0.05"]
    rows += ["0.016,ramp,1.0,4.5,0.1", "0.016,ramp,1.0,4.5,0.1", "0.016,ramp,1.0,4.5,0.1"]
    f.write_text(DATA + "\n".join(rows) + "\n")
    with pytest.warns(ndsweep.NdsweepWarning) as caught:
        data = ndsweep.read_measurements(f, PAPER_CART)
    msg = str(caught[0].message)
    assert "3 exact duplicate row(s)" in msg, msg
    assert "row 1 = row 3" in msg and "row 4 = row 5 = row 6" in msg, msg
    assert data.attrs["duplicate_rows"] == 3 and len(data) == 6
    # rows that differ in any column are not duplicates
    f.write_text(DATA + "0.008,step,,2.7,0.05\n0.008,step,,2.7,0.06\n")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert ndsweep.read_measurements(f, PAPER_CART).attrs["duplicate_rows"] == 0


# ------------------------------------------------------------------ the schemas themselves


def test_schema_defaults_are_the_runtime_defaults():
    """The defaults the reference states are the ones the code uses."""
    fields = {f.name: f.default for f in dataclasses.fields(Cart)}
    for key, spec in CART_SCHEMA.items():
        if spec.default is REQUIRED:
            assert fields[key] is dataclasses.MISSING, key
        else:
            assert fields[key] == spec.default, key
    assert OPTIONAL_DEFAULTS == {
        k: v.default for k, v in CART_SCHEMA.items() if k != "name" and v.default is not REQUIRED
    }
    assert list(GROUP_SCHEMA) == list(GROUP_NAMES)
    for name, spec in GROUP_SCHEMA.items():
        assert spec.default == OPTIONAL_GROUPS.get(name, REQUIRED), name
    settings, thresholds = SolverSettings(), ThresholdSettings()
    for f in dataclasses.fields(SolverSettings):
        assert SOLVER_SCHEMA[f.name].default == getattr(settings, f.name), f.name
    assert SOLVER_SCHEMA["tol"].default == thresholds.tol
    assert SOLVER_SCHEMA["bracket"].default == thresholds.bracket


@pytest.mark.parametrize(
    "rng, inside, outside",
    [
        (Range(0.0, open_lo=True), [1e-300, 5.0], [0.0, -1.0, float("inf"), float("nan")]),
        (Range(0.0, 1.0, open_lo=True), [1.0, 0.5], [0.0, 1.0000001, float("nan")]),
        (Range(0.0, open_lo=True, inf=True), [float("inf"), 0.3], [0.0, float("nan"), -1.0]),
        (Range(hi=1.0, open_hi=True), [-5.0, 0.999], [1.0, float("-inf")]),
    ],
)
def test_range_agrees_with_its_pydantic_type(rng, inside, outside):
    """The vectorised check (grid axes) and the pydantic type (single keys) of a range
    accept exactly the same values."""
    from pydantic import TypeAdapter, ValidationError

    adapter = TypeAdapter(rng.annotation())
    for v in inside:
        assert rng.ok(v) and adapter.validate_python(v) == v or v != v
    for v in outside:
        assert not rng.ok(v)
        with pytest.raises(ValidationError):
            adapter.validate_python(v)


def test_readme_file_reference_is_the_schemas():
    readme = (ROOT / "README.md").read_text()
    m = re.search(
        r"<!-- file reference: the output of `ndsweep reference` -->\n(.*?)\n"
        r"<!-- end of file reference -->",
        readme,
        re.S,
    )
    assert m, "the README has no generated file reference"
    assert m.group(1) == file_reference(), "README out of date: paste `ndsweep reference`"
    # every key of every file appears in it with its unit
    for key, spec in CART_SCHEMA.items():
        unit = spec.unit if spec.unit != "-" else "–"
        assert f"| `{key}` | " in m.group(1) and f" | {unit} | " in m.group(1), key
    for key in DATA_SCHEMA:
        assert f"| `{key}` | " in m.group(1), key


@pytest.mark.parametrize(
    "axis, needle",
    [
        ("step_height = [0.01, 0.2]", "grid axis 'step_height' = 0.2 m is not below the wheel"),
        ("step_height = [-0.01]", "grid axis 'step_height' = -0.01: expected a number > 0 [m]"),
        ("approach_speed = [-1.0]", "'approach_speed' = -1: expected a number >= 0 [m/s]"),
        ("wheel_inertia = [-1e-4]", "'wheel_inertia' = -0.0001: expected a number >= 0 [kg m^2]"),
        ("mu = [0.0]", "grid axis 'mu' = 0: expected a number > 0 or inf"),
    ],
)
def test_si_axes_are_checked_under_their_own_names(tmp_path, axis, needle):
    f = tmp_path / "s.toml"
    f.write_text(
        f'kind = "min_torque"\n[base]\ncart = "{PAPER_CART}"\nstep_height = 0.016\n[grid]\n{axis}\n'
    )
    with pytest.raises(ndsweep.UserError) as err:
        ndsweep.load_study(f)
    assert needle in str(err.value), err.value


def test_files_that_are_not_utf8_are_one_line(tmp_path, capsys):
    for name, argv in (
        ("s.toml", lambda f: ["run", str(f), "--out", str(tmp_path / "r.parquet")]),
        ("c.toml", lambda f: ["torque", "--cart", str(f), "--step-height", "0.016"]),
    ):
        f = tmp_path / name
        f.write_bytes(b"kind = \xff\xfe\n")
        assert main(argv(f)) == 2
        err = capsys.readouterr().err
        assert one_line_error(err) and "not a text file in UTF-8" in err, err


def test_comments_blanks_and_nan_in_data_files(tmp_path):
    """A line starting with # is a comment, a # inside a cell is text; in Parquet a null is
    blank but a NaN is not a number."""
    import numpy as np
    import pandas as pd

    f = tmp_path / "d.csv"
    f.write_text(
        "# a campaign\nstep_height_m,input,torque_Nm,label,torque_sd_Nm\n"
        "  # indented comment\n0.008,step,2.7,run #3,0.05\n"
    )
    rows = ndsweep.read_measurements(f, PAPER_CART, default_sd=0.2)
    assert list(rows.label) == ["run #3"] and list(rows.torque_sd_Nm) == [0.05]
    g = tmp_path / "d.parquet"
    table = {"step_height_m": [0.008, 0.016], "input": ["step", "step"], "torque_Nm": [2.7, 3.9]}
    pd.DataFrame({**table, "torque_sd_Nm": [0.05, None]}).to_parquet(g)
    assert list(ndsweep.read_measurements(g, PAPER_CART, default_sd=0.2).torque_sd_Nm) == [
        0.05,
        0.2,
    ]
    pd.DataFrame({**table, "torque_sd_Nm": [0.05, np.nan]}).to_parquet(g)
    import pyarrow as pa
    import pyarrow.parquet as pq

    nan = pa.table({**table, "torque_sd_Nm": pa.array([0.05, float("nan")], from_pandas=False)})
    pq.write_table(nan, g)
    with pytest.raises(ndsweep.UserError, match=r"'nan' \(row 2, column 'torque_sd_Nm'\)"):
        ndsweep.read_measurements(g, PAPER_CART, default_sd=0.2)
