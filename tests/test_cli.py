"""The command line: outputs, files, and one-line errors with exit code 2."""

import json
import os

import pandas as pd
import pytest

import ndsweep
from ndsweep.cli import main

from .helpers import GOOD, PAPER_CART, ROOT, SUBPROCESS_ENV, assert_png, one_line_error, toml


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "torque" in out and "simulate" in out
    for cmd in ("torque", "simulate"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        assert "--cart" in capsys.readouterr().out


def test_torque_json(capsys, cart, min_torques):
    code, out, _ = run(capsys, "torque", "--cart", PAPER_CART, "--step-height", 0.016, "--json")
    assert code == 0
    d = json.loads(out)
    for key in ("static_torque_Nm", "min_torque_Nm", "t_liftoff_s", "t_top_s", "max_mu_c"):
        assert isinstance(d[key], float), key
    assert d["static_torque_Nm"] == pytest.approx(4.63, rel=0.01)
    # the CLI's answer is the library's (same bisection, dimensional)
    assert d["min_torque_Nm"] == pytest.approx(
        float(min_torques[0.016].torque) * cart.units.torque, rel=1e-12
    )
    assert 0 < d["t_liftoff_s"] < d["t_top_s"]
    assert d["status"] == "ok"


def test_torque_text(capsys):
    code, out, _ = run(capsys, "torque", "--cart", PAPER_CART, "--step-height", 0.016)
    assert code == 0
    assert "static torque" in out and "minimum step torque" in out and "lift-off" in out
    (line,) = [ln for ln in out.splitlines() if "assumes no slip" in ln]
    assert "0.79" in line  # sqrt(h/r (2 - h/r)) / (1 - h/r) at 16 mm


def test_torque_set_overrides_the_cart(capsys, cart):
    """--set changes the cart: the static torque follows the closed form with the new mass,
    and the threshold is the library's for the changed cart."""
    code, out, _ = run(
        capsys,
        *("torque", "--cart", PAPER_CART, "--step-height", 0.016, "--json"),
        *("--set", "mass=25", "--set", "k_vertical=40000"),
    )
    assert code == 0
    d = json.loads(out)
    changed = cart.replace(mass=25.0, k_vertical=40000.0)
    r, b, h, cx = cart.wheel_radius, cart.wheelbase, 0.016, cart.cm_behind
    s = (h * (2 * r - h)) ** 0.5 / r
    assert d["static_torque_Nm"] == pytest.approx(25 * 9.81 * r * s * (b - cx) / (b + r * s))
    p = ndsweep.to_groups(changed, h)
    assert d["groups"]["K_v"] == pytest.approx(40000 * b / (25 * 9.81), rel=1e-12)
    expected = float(ndsweep.min_climb_torque_jit(p).torque) * changed.units.torque
    assert d["min_torque_Nm"] == pytest.approx(expected, rel=1e-12)


def test_simulate_writes_series_and_plot(capsys, tmp_path):
    out_file, png = tmp_path / "run.parquet", tmp_path / "run.png"
    code, out, _ = run(
        capsys,
        "simulate",
        "--cart",
        PAPER_CART,
        "--step-height",
        0.016,
        "--torque",
        4.0,
        "--out",
        out_file,
        "--plot",
        png,
        "--t-offset",
        3.0,
    )
    assert code == 0, out
    df = pd.read_parquet(out_file)
    assert {
        "t_s",
        "theta_rad",
        "c_m",
        "delta_m",
        "contact",
        "alpha_rad",
        "F_N_N",
        "F_T_N",
        "mu_c",
        "Fy_radial_N",
        "Fy_tangential_N",
        "Fy_floor_N",
        "E_kinetic_J",
        "E_spring_J",
        "E_gravity_J",
    } <= set(df.columns)
    assert df.t_s.iloc[0] == pytest.approx(3.0)
    assert df.t_s.is_monotonic_increasing
    assert ndsweep.load(out_file).attrs["ndsweep"]["kind"] == "trajectory"
    assert_png(png, (11, 7.5))


BAD = [
    (["torque", "--cart", "nope.toml", "--step-height", "0.01"], "cart file not found"),
    (["torque", "--cart", PAPER_CART, "--step-height", "0.08"], "step_height"),
    (["torque", "--cart", PAPER_CART, "--step-height", "-1"], "--step-height"),
    (["torque", "--cart", PAPER_CART, "--step-height", "abc"], "--step-height"),
    (["torque", "--cart", PAPER_CART], "--step-height"),
    (["torque", "--cart", PAPER_CART, "--step-height", "0.01", "--set", "mass=-3"], "'mass'"),
    (["torque", "--cart", PAPER_CART, "--step-height", "0.01", "--set", "colour=3"], "'colour'"),
    (["torque", "--cart", PAPER_CART, "--step-height", "0.01", "--input", "ramp"], "--ramp-rate"),
    (["torque", "--cart", PAPER_CART, "--step-height", "0.01", "--input", "pulse"], "--input"),
    (["simulate", "--cart", PAPER_CART, "--step-height", "0.01", "--out", "x.parquet"], "--torque"),
    (["frobnicate"], "invalid choice"),
]


@pytest.mark.parametrize("argv, needle", BAD)
def test_bad_arguments_one_line_exit_2(capsys, argv, needle):
    code, out, err = run(capsys, *argv)
    assert code == 2 and one_line_error(err) and needle in err, err


@pytest.mark.parametrize(
    "key, value", [("wheelbase", 0.1), ("k_radial", 0), ("bogus", 1), ("wheel_inertia", -1e-3)]
)
def test_bad_cart_file_one_line_exit_2(capsys, tmp_path, key, value):
    f = tmp_path / "bad.toml"
    f.write_text(toml({**GOOD, key: value}))
    code, _, err = run(capsys, "torque", "--cart", f, "--step-height", 0.01)
    assert code == 2 and one_line_error(err) and f"'{key}'" in err, err


def test_version(capsys):
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"ndsweep {version('ndsweep')}"


def test_resume_and_restart_are_exclusive(capsys):
    code, _, err = run(capsys, "run", ROOT / "studies" / "fig7.toml", "--resume", "--restart")
    assert code == 2 and one_line_error(err) and "--resume" in err and "--restart" in err


def test_json_is_strict(capsys):
    """No NaN or Infinity in --json: the default corner friction (inf) is null."""

    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant}")

    code, out, _ = run(capsys, "torque", "--cart", PAPER_CART, "--step-height", 0.016, "--json")
    assert code == 0
    d = json.loads(out, parse_constant=refuse)
    assert d["groups"]["mu_corner"] is None and d["min_torque_Nm"] > 0


def test_operating_system_errors_are_one_line(tmp_path, capsys):
    folder = tmp_path / "a_folder"
    folder.mkdir()
    code, _, err = run(capsys, "torque", "--cart", folder, "--step-height", 0.016)
    assert code == 2 and one_line_error(err) and str(folder) in err
    with pytest.raises(IsADirectoryError):  # --debug shows the traceback instead
        main(["--debug", "torque", "--cart", str(folder), "--step-height", "0.016"])


def test_closed_pipe_ends_quietly():
    """`ndsweep ... | true`: the reader is gone before the output comes; no traceback."""
    import subprocess
    import sys

    cmd = (
        f"set -o pipefail; {sys.executable} -m ndsweep.cli torque --cart {PAPER_CART} "
        "--step-height 0.016 --json | true"
    )
    r = subprocess.run(
        ["bash", "-c", cmd], capture_output=True, text=True, timeout=300, env=SUBPROCESS_ENV
    )
    assert r.returncode == 0 and "Traceback" not in r.stderr and r.stderr == "", r.stderr


def test_written_files_honour_the_umask(tmp_path):
    """Results are written atomically through a temporary file; they still get the
    permissions of a plainly created file (0666 less the umask), not mkstemp's 0600."""

    from ndsweep.atomic import atomic_write_text

    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")
        plain = tmp_path / "b.txt"
        plain.write_text("x")
        assert (tmp_path / "a.txt").stat().st_mode & 0o777 == plain.stat().st_mode & 0o777
        assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(old)


def test_the_command_line_pauses_the_garbage_collector_for_its_imports_only(tmp_path):
    """`entry` pauses Python's cyclic garbage collector while a command imports what it
    needs (its full collections walked every object JAX and pandas made, some 0.15 s of a
    warm start-up), then freezes those objects, and the command's own work runs with it on
    again: a long sweep must not keep its cyclic garbage."""
    import subprocess
    import sys

    script = f"""
import gc, json, sys
seen = dict(collections=[], freezes=[])
gc.callbacks.append(lambda phase, info: phase == "start" and seen["collections"].append(
    gc.get_freeze_count() > 0))
freeze = gc.freeze
def recording_freeze():
    seen["freezes"].append([m in sys.modules for m in ("jax", "pandas", "ndsweep.study.sweep")])
    freeze()
gc.freeze = recording_freeze
import os
real_exit = os._exit
def report(code=0):
    print(json.dumps(seen), flush=True)
    real_exit(code)
os._exit = report
sys.argv = ["ndsweep", "run", {str(ROOT / "studies" / "fig2.toml")!r}, "--out",
            {str(tmp_path / "fig2.parquet")!r}, "--no-progress"]
from ndsweep.cli import entry
seen["collections"].clear()  # from here on: the command
entry()
"""
    r = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        timeout=300,
        env=SUBPROCESS_ENV,
    )
    assert r.returncode == 0, r.stderr
    seen = json.loads(r.stdout.splitlines()[-1])
    # one freeze, once the command's heavy imports are done; no collection before it, and
    # the collector at work after it
    assert seen["freezes"] == [[True, True, True]]
    assert seen["collections"] and all(seen["collections"])


def test_every_command_that_computes_ends_the_garbage_collectors_pause():
    """Each command but `reference` (which prints a table and exits) calls `_imports_done`:
    one that did not would run its whole work, a fit or a sweep of hours, with the
    collector paused."""
    from ndsweep import cli

    missing = [
        name
        for name, command in cli._COMMANDS.items()
        if name != "reference" and "_imports_done" not in command.__code__.co_names
    ]
    assert missing == []
