"""The `ndsweep` command line: a thin layer over the Python API.

User mistakes (bad files, impossible carts, bad arguments) print one line, `ndsweep: error:
...`, and exit with code 2; no traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import os
import sys
import warnings
from pathlib import Path
from typing import Any, NoReturn

from .defaults import DEFAULT_HORIZON, DEFAULT_RTOL, DEFAULT_TOL
from .errors import UserError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2, instead of usage + message
        raise UserError(f"{self.prog}: error: {message}")


def _positive(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def _count(text):
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a positive whole number")
    return value


def _number(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return v


def _friction_coefficient(text: str) -> float:
    """A friction coefficient: a number > 0, or inf (no slip)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0 (inf: no slip), got {text}")
    return v


def _non_negative(text: str) -> float:
    v = _number(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


def _add_design_args(p):
    p.add_argument("--cart", required=True, help="cart file (TOML, SI units)")
    p.add_argument("--step-height", required=True, type=_positive, help="step height h [m]")
    p.add_argument(
        "--input",
        choices=("step", "ramp"),
        default="step",
        help="torque input: a step from the preload, or a ramp (default: step)",
    )
    p.add_argument("--ramp-rate", type=_positive, help="ramp rate [N m/s] (ramp input)")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a cart key (repeatable), e.g. --set k_vertical=9e4",
    )
    p.add_argument(
        "--horizon",
        type=_positive,
        help="simulated time after the input starts [s] (default, as in studies: "
        f"{DEFAULT_HORIZON:g} time units sqrt(b/g) for a step, 3 s on the paper's cart; "
        "for a ramp, until it passes 1.5x the static torque, plus settling)",
    )
    p.add_argument(
        "--clamp-floor",
        action="store_true",
        help="clamp the floor spring-damper force at zero (it cannot pull)",
    )
    p.add_argument(
        "--mu",
        type=_friction_coefficient,
        help="Coulomb friction coefficient of the tire at both contacts, corner and floor "
        "(friction model; default: no slip at the corner, a frictionless floor)",
    )
    p.add_argument("--mu-corner", type=_friction_coefficient, help="corner friction only")
    p.add_argument("--mu-floor", type=_non_negative, help="floor friction only")
    p.add_argument(
        "--approach-speed",
        type=_non_negative,
        help="the wheel rolls into the corner at this speed [m/s] (default 0: it starts at "
        "rest against the corner)",
    )
    p.add_argument(
        "--rtol",
        type=_positive,
        default=DEFAULT_RTOL,
        help=f"solver rtol (default {DEFAULT_RTOL:g})",
    )


def _add_torque(sub: Any) -> None:
    p = sub.add_parser(
        "torque",
        help="static and minimum climbing torque of one design",
        description="Print the rigid static torque, the minimum climbing torque "
        "(step: bisection; ramp: torque at the last lift-off), and "
        "lift-off/top times and max mu_c of a climbing run.",
    )
    _add_design_args(p)
    p.add_argument(
        "--tol",
        type=_positive,
        default=DEFAULT_TOL,
        help=f"bisection tolerance, relative to the static torque (default {DEFAULT_TOL:g})",
    )
    p.add_argument(
        "--margin",
        type=_number,
        default=0.01,
        help="times are reported at the minimum torque plus this [N m] "
        "(default 0.01; at the threshold itself the top time diverges)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _add_simulate(sub: Any) -> None:
    p = sub.add_parser(
        "simulate",
        help="one run, saved as a time series",
        description="Simulate one design and write its time series (SI units) "
        "to Parquet, optionally with a Fig. 4-6-style picture.",
    )
    _add_design_args(p)
    p.add_argument("--torque", type=_number, help="step level T_f [N m] (step input)")
    p.add_argument("--out", required=True, help="output Parquet file")
    p.add_argument(
        "--force", action="store_true", help="overwrite an --out that is not an ndsweep run"
    )
    p.add_argument("--plot", help="output PNG picture")
    p.add_argument(
        "--t-offset",
        type=_number,
        default=0.0,
        help="add this to the time axis [s] (the paper steps the torque at 3 s)",
    )


def _add_run_and_plot(sub: Any) -> None:
    p = sub.add_parser(
        "run",
        help="run a sweep study, write its Parquet results",
        description="Run a study file (TOML): every grid point in jitted, "
        "vmapped chunks, saved as they finish; --resume continues "
        "an interrupted run.",
    )
    p.add_argument("study", help="study file (TOML)")
    p.add_argument("--out", help="result file (default: results/<study name>.parquet)")
    again = p.add_mutually_exclusive_group()
    again.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run, redoing only unfinished chunks",
    )
    again.add_argument(
        "--restart",
        action="store_true",
        help="discard the saved chunks of an interrupted run and start again",
    )
    p.add_argument("--plot", help="also draw the result's picture to this PNG")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--force",
        action="store_true",
        help="overwrite an existing --out that is not a previous result of this study",
    )
    p.add_argument(
        "--yes",
        action="store_true",
        help="run a grid larger than the study's [run] max_points (default 1e7 points)",
    )
    p.add_argument(
        "--devices",
        type=_count,
        help="JAX devices a chunk is split over (default all: one per CPU core, or the "
        "GPUs); with --executor dask, each local worker's",
    )
    scale = p.add_argument_group("scale-out on Dask (pip install 'ndsweep[dask]')")
    scale.add_argument(
        "--executor",
        choices=("local", "dask"),
        default="local",
        help="compute the chunks in this process (local, the default) or as Dask tasks",
    )
    where = scale.add_mutually_exclusive_group()
    where.add_argument(
        "--scheduler", help="address of a running Dask scheduler (tcp://HOST:PORT, tls://...)"
    )
    where.add_argument(
        "--workers",
        type=_count,
        help="worker processes of the local Dask cluster started when no --scheduler is "
        "given (default: one per core)",
    )
    scale.add_argument(
        "--timeout",
        type=_positive,
        default=20.0,
        help="seconds to wait for the scheduler and a first worker (default 20)",
    )
    scale.add_argument("--tls-ca-file", help="TLS: the scheduler's CA certificate (PEM)")
    scale.add_argument("--tls-cert", help="TLS: this client's certificate (PEM)")
    scale.add_argument("--tls-key", help="TLS: this client's private key (PEM)")

    p = sub.add_parser(
        "plot",
        help="draw a result file's picture",
        description="Draw the right picture for the study kind: curves with "
        "the static reference (min_torque, static), filled contour "
        "maps (two axes, style map), climb maps (climb_map).",
    )
    p.add_argument("result", help="result file written by `ndsweep run`")
    p.add_argument("--x", help="column on the x axis")
    p.add_argument("--y", help="column on the y axis (value for curves, axis for maps)")
    p.add_argument("--hue", help="one curve per value of this column")
    p.add_argument("--out", help="output PNG (default: the result's name with .png)")


_FIT_COMMANDS = {
    "calibrate": (
        "fit cart parameters to measured thresholds",
        "Fit the --free cart parameters (bounded weighted least squares, from a coarse "
        "grid) to a measured-data file and write the fitted cart with 1-sigma "
        "uncertainties as comments.",
    ),
    "discover": (
        "find, name and add the effect missing from the model",
        "Calibrate the baseline, report where it disagrees with the data, fit every "
        "candidate effect, decide (none / the effect's name / ambiguous), write the "
        "augmented cart and a report (report.json, report.md, before_after.png); where "
        "the verdict is ambiguous or unexplained, propose the next experiments.",
    ),
    "plan": (
        "propose the measurements that best tell the leading models apart",
        "Fit the baseline and the candidate effects as `discover` does, then search the "
        "conditions a lab can set (step height, step or ramp input, ramp rate, preload, "
        "payload) for where the leading models' predicted thresholds lie furthest apart, "
        "in units of the measurement sd; write plan.json and plan.md.",
    ),
}


def _add_fit_commands(sub: Any) -> None:
    for name, (help_, desc) in _FIT_COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=desc)
        p.add_argument("data", help="measured data (CSV or Parquet, one row per condition)")
        p.add_argument("--cart", required=True, help="cart file (TOML, SI units)")
        p.add_argument(
            "--free",
            default=None if name == "calibrate" else "k_vertical",
            required=name == "calibrate",
            help="comma-separated cart keys to fit"
            + (", e.g. k_vertical,k_radial" if name == "calibrate" else " (default: k_vertical)"),
        )
        p.add_argument("--sd", type=_positive, help="torque sd [N m] for rows without one")
        p.add_argument(
            "--set",
            action="append",
            metavar="KEY=VALUE",
            help="override a cart key (repeatable), e.g. --set wheel_inertia=8e-4",
        )
        if name != "calibrate":
            p.add_argument(
                "--effects",
                help="comma-separated candidate effects (default: the whole library)",
            )
            p.add_argument("--out", required=True, help="output folder")
            if name == "plan":
                p.add_argument(
                    "--leaders",
                    help="comma-separated models to tell apart (baseline, effects, fitted "
                    "pairs a+b; default: the verdict's leading ones)",
                )
        else:
            p.add_argument("--out", required=True, help="output cart file (TOML)")
        p.add_argument(
            "--force",
            action="store_true",
            help="write --out even where it holds something ndsweep did not write",
        )


def _add_reference(sub: Any) -> None:
    sub.add_parser(
        "reference",
        help="print the reference of every file format (Markdown)",
        description="Print the keys of cart, study and measured-data files: type, unit, "
        "range, default and meaning, from the schemas that validate them (the README's "
        "file reference is this output).",
    )


def file_reference() -> str:
    """The Markdown reference of the cart, study and data files, from their schemas."""
    from .calibration.data import DATA_SCHEMA
    from .model.cart import CART_SCHEMA
    from .schema import reference_table
    from .study.schemas import TABLES

    notes = {
        "[base.groups]": "Without a cart. A required group may be a grid axis instead; a "
        "static study needs only h_r, b_r and cx_b. The same ranges hold for grid axes.",
        "[grid]": "Every group is an axis too, with the ranges of [base.groups]; these are "
        "the other axes. An axis is a list, {linspace = [a, b, n]} or {logspace = [a, b, n]} "
        "(n an integer); the grid is their product, in file order, the last axis fastest (a "
        "step_height axis is put last).",
        "[solver]": "All optional. `horizon_s` and `ramp_rate_Nm_s` need a cart.",
    }
    parts = ["#### Cart files (TOML, SI units)", "", reference_table(CART_SCHEMA), ""]
    for table, keys in TABLES.items():
        header = {"[base.groups]": "group", "[grid]": "axis"}.get(table, "key")
        note = [notes[table], ""] if table in notes else []
        parts += [f"#### Study files: {table}", "", *note, reference_table(keys, header), ""]
    parts += [
        "#### Measured-data files (CSV or Parquet, one row per condition)",
        "",
        reference_table(DATA_SCHEMA, "column"),
        "",
        "Any numeric cart key may also be a column: it overrides the cart for that row.",
    ]
    return "\n".join(parts)


def _imports_done() -> None:
    """End the start-up's pause of Python's cyclic garbage collector (`entry`): the
    objects the imports made are frozen (moved out of the collector's generations, so that
    its collections no longer walk them), and it runs again for what the command makes."""
    global _gc_paused
    if _gc_paused:
        _gc_paused = False
        gc.freeze()
        gc.enable()


_gc_paused = False  # `entry` paused the collector for the start-up's imports


def cmd_reference(args: argparse.Namespace) -> int:
    print(file_reference())
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The `ndsweep` argument parser."""
    from . import __version__

    parser = _Parser(
        prog="ndsweep",
        description="Step-climbing dynamics of a cart with deformable wheels (JAX/diffrax).",
    )
    parser.add_argument("--version", action="version", version=f"ndsweep {__version__}")
    parser.add_argument(
        "--debug",
        action="store_true",
        help="show the traceback of an operating-system error (a missing folder, a full "
        "disk, ...) instead of its one-line message",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    _add_torque(sub)
    _add_simulate(sub)
    _add_run_and_plot(sub)
    _add_fit_commands(sub)
    _add_reference(sub)
    return parser


def _keys(text: str, what: str) -> list[str]:
    keys = [k.strip() for k in text.split(",") if k.strip()]
    if not keys:
        raise UserError(f"{what}: give at least one name")
    if len(set(keys)) != len(keys):
        raise UserError(f"{what}: a name is given twice")
    return keys


def parse_set_options(items: list[str] | None) -> dict[str, float]:
    """Parse `--set key=value` items into cart-key overrides."""
    from .model.cart import CART_KEYS

    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep:
            raise UserError(f"--set expects key=value, got '{item}'")
        if key not in CART_KEYS:
            raise UserError(f"--set: unknown cart key '{key}' (known: {', '.join(CART_KEYS)})")
        try:
            out[key] = float(value)
        except ValueError:
            raise UserError(f"--set {key}: '{value}' is not a number") from None
    return out


def _fit_table(fit: Any) -> str:
    return ", ".join(
        f"{k} = {fit.values[k]:.5g} +- {fit.sigmas[k]:.2g} {p.unit}"
        for k, p in zip(fit.values, fit.params, strict=True)
    )


def _written_by_ndsweep(path: Path) -> bool | None:
    """Whether an existing cart file was written by `ndsweep calibrate` or `discover`."""
    if not path.exists():
        return None
    try:
        with open(path, errors="replace") as f:
            return "ndsweep" in f.readline()
    except OSError:
        return False


def cmd_calibrate(args: argparse.Namespace) -> int:
    from .calibration.discover import calibrate
    from .model.cart import load_cart
    from .study.store import check_output

    _imports_done()
    out = Path(args.out)
    for given in (args.cart, args.data):
        if out.exists() and out.resolve() == Path(given).resolve():
            raise UserError(f"--out {out} is the input {given}; give another file")
    check_output(out, _written_by_ndsweep(out), args.force, "a cart written by ndsweep")
    cart = load_cart(args.cart, parse_set_options(args.set))
    free = _keys(args.free, "--free")
    rep = calibrate(args.data, cart, free, sd=args.sd)
    f = rep.fit
    rep.write(
        args.out,
        [f"Calibrated by `ndsweep calibrate {args.data}` from {args.cart}: {', '.join(free)}"],
    )
    print(f"{_fit_table(f)}; chi2 {f.chi2:.2f} on {f.dof} dof, RMS z {f.gap:.2f}")
    for r in rep.rows:
        print(
            f"  {r['label']:28s} measured {r['measured_Nm']:7.3f}  "
            f"simulated {r['simulated_Nm']:7.3f}  z {r['z']:+6.2f}"
        )
    print(f"wrote {args.out}")
    return 0


def _discovery_inputs(
    args: argparse.Namespace, marker: str
) -> tuple[Any, list[str], list[str] | None]:
    """What `discover` and `plan` check before fitting: the output folder (`marker` marks
    an earlier output), the cart with its --set overrides, --free and --effects."""
    from .model.cart import load_cart
    from .model.effects import get_effect
    from .study.store import check_output_folder

    check_output_folder(Path(args.out), marker, args.force)
    cart = load_cart(args.cart, parse_set_options(args.set))
    free = _keys(args.free, "--free")
    effects = _keys(args.effects, "--effects") if args.effects else None
    for e in effects or []:
        get_effect(e)
    return cart, free, effects


def cmd_plan(args: argparse.Namespace) -> int:
    from .calibration.discover import discover
    from .calibration.files import write_plan
    from .calibration.plan import describe

    _imports_done()
    cart, free, effects = _discovery_inputs(args, "plan.json")
    leaders = _keys(args.leaders, "--leaders") if args.leaders else None
    rep = discover(
        args.data,
        cart,
        free,
        effects,
        sd=args.sd,
        log=lambda m: print(m, flush=True),
        plan=True,
        leaders=leaders,
    )
    out = Path(args.out)
    write_plan(out, rep, Path(args.data).name)
    print(f"verdict: {rep.named_effect} ({rep.reason})")
    if rep.next_experiments:
        print(f"to tell {', '.join(rep.leaders)} apart, {describe(rep.next_experiments[0])}")
    else:
        print("no condition of the search tells the leaders apart (every one is implausible)")
    print(f"wrote {out}/plan.json, plan.md")
    return 0


def cmd_discover(args: argparse.Namespace) -> int:
    from .calibration.discover import discover

    _imports_done()
    cart, free, effects = _discovery_inputs(args, "report.json")
    rep = discover(args.data, cart, free, effects, sd=args.sd, log=lambda m: print(m, flush=True))
    out = Path(args.out)
    rep.write(out, Path(args.data).name, f"`ndsweep discover {args.data}` from {args.cart}")
    print(f"named effect: {rep.named_effect} ({rep.reason})")
    print(
        f"gap (RMS z): {rep.gap_before:.2f} -> {rep.gap_after:.2f}; "
        f"cross-validated: {rep.gap_before_cv:.2f} -> {rep.gap_after_cv:.2f}"
    )
    if rep.next_experiments:
        from .calibration.plan import describe

        print(f"next: {describe(rep.next_experiments[0])}")
    print(f"wrote {out}/report.json, report.md, before_after.png, cart_augmented.toml")
    return 0


def _security(args: argparse.Namespace) -> Any:
    """Dask's TLS settings from the CLI's options (None: Dask's own configuration)."""
    files = {
        "--tls-ca-file": args.tls_ca_file,
        "--tls-cert": args.tls_cert,
        "--tls-key": args.tls_key,
    }
    given = {k: v for k, v in files.items() if v}
    if not given:
        return None
    if args.executor != "dask" or not args.scheduler:
        raise UserError(f"{next(iter(given))} goes with --executor dask --scheduler tls://...")
    for flag, path in given.items():
        if not Path(path).is_file():
            raise UserError(f"{flag} {path}: no such file")
    try:
        from distributed.security import Security
    except ImportError:
        from .study.executors import dask_missing

        raise dask_missing() from None
    return Security(
        tls_ca_file=args.tls_ca_file,
        tls_client_cert=args.tls_cert,
        tls_client_key=args.tls_key,
        require_encryption=True,
    )


def cmd_run(args: argparse.Namespace) -> int:
    from .study.executors import make_executor

    security = _security(args)
    executor = make_executor(  # option mistakes and a missing Dask: refused before JAX
        args.executor,
        scheduler=args.scheduler,
        workers=args.workers,
        devices=args.devices if args.executor == "dask" else None,
        security=security,
        timeout=args.timeout,
    )
    if args.executor == "dask":  # its errors are reported here in one line each
        import logging

        logging.getLogger("distributed").setLevel(logging.CRITICAL)
    if args.devices is not None and args.executor == "local":
        from .config import ensure_configured

        ensure_configured(devices=args.devices)  # before JAX starts
    from .study.io import result_files
    from .study.spec import load_study
    from .study.sweep import is_dataset_path, run_study

    _imports_done()
    study = load_study(args.study, yes=args.yes)
    if args.devices is not None and args.executor == "local":
        from .config import sweep_devices

        sweep_devices()  # fewer devices than asked for: refused before anything runs
    if args.out:
        out = Path(args.out)
        dataset = is_dataset_path(args.out)
    else:  # the default folder is made; a folder the user names must exist
        out = Path("results") / (Path(args.study).stem + ".parquet")
        out.parent.mkdir(exist_ok=True)
        dataset = False
    run_study(
        study,
        out,
        resume=args.resume,
        restart=args.restart,
        progress=not args.no_progress,
        force=args.force,
        yes=args.yes,
        load_result=False,  # the result is not held in memory unless it is plotted
        executor=executor,
        dataset=dataset,
    )
    import pyarrow.parquet as pq

    rows = 0
    counts: dict[str, int] = {}
    for path in result_files(out):
        result = pq.ParquetFile(path)
        rows += result.metadata.num_rows
        if "status" in result.schema_arrow.names:  # row group by row group
            for batch in result.iter_batches(columns=["status"]):
                for k, v in batch.column(0).to_pandas().value_counts().items():
                    counts[k] = counts.get(k, 0) + int(v)
    what = "dataset folder " if dataset else ""
    print(f"wrote {what}{out} ({rows} rows" + (f"; status {counts}" if counts else "") + ")")
    if args.plot:
        from .study.io import load
        from .study.plot import plot_result

        df = load(out)
        plot_result(df, df.attrs["ndsweep"], args.plot)
        print(f"wrote {args.plot}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from .study.io import load
    from .study.plot import plot_result
    from .study.schemas import KINDS

    _imports_done()
    df = load(args.result)
    meta = df.attrs["ndsweep"]
    if meta.get("kind") not in KINDS:
        raise UserError(f"{args.result}: not a study result (kind {meta.get('kind')!r})")
    out = args.out or str(Path(args.result).with_suffix(".png"))
    plot_result(df, meta, out, x=args.x, y=args.y, hue=args.hue)
    print(f"wrote {out}")
    return 0


def _design(args):
    """(cart, groups, solver settings, threshold settings, ramp rate or None) of the args."""
    from .engine.settings import SolverSettings, ThresholdSettings
    from .model.cart import load_cart, to_groups

    overrides = parse_set_options(args.set)
    # --mu inf is the no-slip model: a corner that cannot slip and a frictionless floor
    mu_floor = None if args.mu is None else (args.mu if math.isfinite(args.mu) else 0.0)
    for key, value in (
        ("corner_friction", args.mu),
        ("floor_friction", mu_floor),
        ("corner_friction", args.mu_corner),
        ("floor_friction", args.mu_floor),
        ("approach_speed", args.approach_speed),
    ):
        if value is not None:
            overrides[key] = value
    cart = load_cart(args.cart, overrides)
    groups = to_groups(cart, args.step_height, clamp_floor=args.clamp_floor)
    args.notes = _check_start(groups, cart, f"{args.cart} at step {args.step_height} m")
    if args.input == "ramp" and args.ramp_rate is None:
        raise UserError("--input ramp needs --ramp-rate [N m/s]")
    solver = SolverSettings(rtol=args.rtol, atol=args.rtol * 1e-2).for_groups(groups)
    if solver.friction and not cart.wheel_inertia > 0:
        raise UserError(
            f"{args.cart}: wheel_inertia must be > 0 with friction or an approach speed, got "
            f"{cart.wheel_inertia:g} (a massless wheel would spin up at once when it slips; "
            "the paper cart's wheel has about 8e-4 kg m^2: --set wheel_inertia=8e-4)"
        )
    horizon = None if args.horizon is None else cart.units.to_nd(args.horizon, "time")
    thresholds = ThresholdSettings(tol=getattr(args, "tol", DEFAULT_TOL), horizon=horizon)
    rate = None if args.ramp_rate is None else cart.units.to_nd(args.ramp_rate, "torque_rate")
    return cart, groups, solver, thresholds, rate


def _check_start(groups: Any, cart: Any, where: str) -> list[str]:
    """Refuse an impossible start (UserError); warn about a doubtful one (its lines)."""
    from .errors import NdsweepWarning
    from .model.plausibility import check_start, screen

    notes = screen(check_start(groups.as_dict(), units=cart.units), 1, where)
    for line in notes:
        warnings.warn(f"{where}: doubtful starting state: {line}", NdsweepWarning, stacklevel=2)
    return notes


def cmd_torque(args: argparse.Namespace) -> int:
    from .engine.jitted import ramp_threshold_jit, threshold_and_run
    from .engine.status import STATUS_NAMES
    from .model.static import rigid_min_friction, static_torque

    _imports_done()
    cart, p, solver, thresholds, rate = _design(args)
    u = cart.units
    t_static = u.to_si(float(static_torque(p.h_r, p.b_r, p.cx_b)), "torque")
    if args.input == "step":
        horizon = thresholds.step_horizon_for(p)
        margin = u.to_nd(args.margin, "torque")
        th, run = threshold_and_run(p, margin, solver, thresholds, horizon)
        t_min = u.to_si(float(th.torque), "torque")
        t_run = t_min + args.margin
    else:
        horizon = thresholds.ramp_horizon_for(p, rate)
        th = ramp_threshold_jit(p, rate, settings=solver, thresholds=thresholds, horizon=horizon)
        t_min = u.to_si(float(th.torque), "torque")
        t_run = None
        run = th.run
    out = {
        "input": args.input,
        "step_height_m": args.step_height,
        "static_torque_Nm": t_static,
        "min_torque_Nm": t_min,
        "torque_for_times_Nm": t_run,
        "horizon_s": u.to_si(float(horizon), "time"),
        "t_liftoff_s": u.to_si(float(run.t_liftoff), "time"),
        "t_top_s": u.to_si(float(run.t_top), "time"),
        "max_mu_c": float(run.max_mu_c),
        "mu_min_quasi_static": float(rigid_min_friction(p.h_r)),
        "min_F_N_N": u.to_si(float(run.min_F_N), "force"),
        "status": STATUS_NAMES[int(th.status)],
        "groups": p.as_dict(),
        "contact_model": solver.contact,
        "warnings": args.notes,
    }
    if solver.friction:
        out.update(
            mu_corner=cart.corner_friction,
            mu_floor=cart.floor_friction,
            approach_speed_m_s=cart.approach_speed,
            slip_time_corner_s=u.to_si(float(run.slip_time_corner), "time"),
            slip_time_floor_s=u.to_si(float(run.slip_time_floor), "time"),
            slip_distance_corner_m=u.to_si(float(run.slip_distance_corner), "length"),
            slip_distance_floor_m=u.to_si(float(run.slip_distance_floor), "length"),
            max_slip_speed_m_s=u.to_si(float(run.max_slip_speed), "velocity"),
            n_slip_switches=int(run.n_slip_switches),
            n_separations=int(run.n_separations),
            slip_work_J=u.to_si(float(run.slip_work), "energy"),
        )
    if args.input == "ramp":
        out["ramp_rate_Nm_s"] = args.ramp_rate
    if args.json:
        print(strict_json(out))
    else:
        _print_torque(args, cart, p, out)
    return 0


def _print_torque(args: argparse.Namespace, cart: Any, p: Any, out: dict) -> None:
    name = cart.name or args.cart
    rate = f" at {args.ramp_rate} N m/s" if args.input == "ramp" else ""
    print(
        f"{name}: step {1e3 * args.step_height:.2f} mm (h/r = {p.as_dict()['h_r']:.4f}), "
        f"{args.input} input{rate}"
    )
    print(f"  static torque (rigid wheel)  {out['static_torque_Nm']:8.4f} N m")
    label = "minimum step torque" if args.input == "step" else "ramp threshold"
    print(f"  {label:<28} {out['min_torque_Nm']:8.4f} N m   status {out['status']}")
    t_run = out["torque_for_times_Nm"]
    at = f"at {t_run:.4f} N m" if t_run is not None else "in the ramp run"
    print(
        f"  {at}: lift-off {out['t_liftoff_s']:.3f} s, top {out['t_top_s']:.3f} s "
        f"after the input starts, max mu_c {out['max_mu_c']:.2f}"
    )
    if out["contact_model"] == "friction":
        print(
            f"  friction model: mu_corner {out['mu_corner']:g}, mu_floor {out['mu_floor']:g}, "
            f"approach speed {out['approach_speed_m_s']:g} m/s"
        )
        print(
            f"  {at}: the corner slips {out['slip_time_corner_s']:.3f} s "
            f"({1e3 * out['slip_distance_corner_m']:.2f} mm), the floor "
            f"{out['slip_time_floor_s']:.3f} s ({1e3 * out['slip_distance_floor_m']:.2f} mm); "
            f"{out['n_slip_switches']} stick/slip switches, "
            f"{out['n_separations']} corner separations"
        )
        return
    print(
        f"  assumes no slip at the corner: this climb needs mu_c up to {out['max_mu_c']:.2f} "
        f"(a quasi-static climb needs {out['mu_min_quasi_static']:.2f}); --mu answers for "
        "a given friction"
    )


def _is_trajectory(path: Path) -> bool | None:
    """Whether an existing file is a time series written by `ndsweep simulate`."""
    from .study.io import read_metadata

    if not path.exists():
        return None
    try:
        return read_metadata(path).get("kind") == "trajectory"
    except UserError:
        return False


def cmd_simulate(args: argparse.Namespace) -> int:
    from .engine.status import STATUS_NAMES
    from .engine.trajectory import trajectory, trajectory_to_si
    from .model.inputs import ramp_input, step_input
    from .study.io import write_parquet
    from .study.store import check_output

    _imports_done()
    cart, p, solver, thresholds, rate = _design(args)
    check_output(Path(args.out), _is_trajectory(Path(args.out)), args.force, "an ndsweep run")
    u = cart.units
    if args.input == "step":
        if args.torque is None:
            raise UserError("--input step needs --torque [N m]")
        inp = step_input(u.to_nd(args.torque, "torque"))
        horizon = thresholds.step_horizon_for(p)
    else:
        inp = ramp_input(p.preload_mgb, rate)
        horizon = thresholds.ramp_horizon_for(p, rate)
    df, run = trajectory(p, inp, horizon, solver)
    si = trajectory_to_si(df, u, t_offset=args.t_offset)
    meta = {
        "kind": "trajectory",
        "cart": cart.to_dict(),
        "step_height_m": args.step_height,
        "input": args.input,
        "torque_Nm": args.torque,
        "ramp_rate_Nm_s": args.ramp_rate,
        "groups": p.as_dict(),
        "settings": dataclasses.asdict(solver),
        "climbed": bool(run.climbed),
        "status": STATUS_NAMES[int(run.status)],
        "warnings": args.notes,
    }
    write_parquet(si, args.out, meta)
    print(
        f"wrote {args.out} ({len(si)} rows): climbed {bool(run.climbed)}, "
        f"status {meta['status']}, lift-off {u.to_si(float(run.t_liftoff), 'time'):.3f} s, "
        f"top {u.to_si(float(run.t_top), 'time'):.3f} s, switches {int(run.n_switches)}"
    )
    if args.plot:
        from .study.plot import plot_trajectory

        what = (
            f"step {args.torque:.2f} N m"
            if args.input == "step"
            else f"ramp {args.ramp_rate} N m/s"
        )
        title = f"{cart.name or args.cart}: h = {1e3 * args.step_height:.2f} mm, {what}"
        plot_trajectory(si, args.plot, title=title)
        print(f"wrote {args.plot}")
    return 0


_COMMANDS = {
    "torque": cmd_torque,
    "simulate": cmd_simulate,
    "run": cmd_run,
    "plot": cmd_plot,
    "calibrate": cmd_calibrate,
    "discover": cmd_discover,
    "plan": cmd_plan,
    "reference": cmd_reference,
}


def strict_json(obj: Any) -> str:
    """`obj` as strict JSON: every NaN or infinite number becomes null (a JSON reader
    refuses NaN and Infinity; the README says which keys can be null)."""

    def clean(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    return json.dumps(clean(obj), allow_nan=False)


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: Any = None,
    line: str | None = None,
) -> None:
    """ndsweep's own warnings as one line each; others as Python shows them."""
    from .errors import NdsweepWarning

    if issubclass(category, NdsweepWarning):
        print(f"ndsweep: warning: {message}", file=sys.stderr)
    else:
        _python_showwarning(message, category, filename, lineno, file, line)


_python_showwarning = warnings.showwarning


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv[:1]
    warnings.showwarning = _show_warning
    try:
        args = build_parser().parse_args(argv)  # light: no JAX until a command needs it
        return _COMMANDS[args.command](args)
    except BrokenPipeError:  # the reader went away (e.g. `| head`): end quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except OSError as err:  # a missing folder, no permission, a full disk, ...
        if debug:
            raise
        where = f": {err.filename}" if err.filename else ""
        print(f"ndsweep: error: {err.strerror or err}{where}", file=sys.stderr)
        return 2
    except MemoryError:
        if debug:
            raise
        print("ndsweep: error: out of memory (a grid or a chunk too large?)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "ndsweep: interrupted (finished chunks are kept; rerun with --resume)", file=sys.stderr
        )
        return 130
    except UserError as err:
        msg = str(err)
        if not msg.startswith("ndsweep"):
            msg = f"ndsweep: error: {msg}"
        print(msg.splitlines()[0] if msg else "ndsweep: error", file=sys.stderr)
        return 2
    finally:
        warnings.showwarning = _python_showwarning


def entry() -> NoReturn:
    """The `ndsweep` command: `main`, then an exit that skips the interpreter's teardown
    (a quarter of a second of freeing JAX's and the modules' objects, for nothing: every
    file ndsweep writes is written atomically and synced before `main` returns).

    Python's cyclic garbage collector is paused until the command has imported what it
    needs (`_imports_done`): its full collections walk every object the imports made
    (JAX, pandas, pydantic), and took 0.15 to 0.2 s of a warm study's 2 s start-up for
    some tens of objects freed."""
    global _gc_paused
    gc.disable()
    _gc_paused = True
    code = main()
    try:
        sys.stdout.flush()
    except BrokenPipeError:  # the reader went away: nothing more to say
        pass
    except OSError as err:  # a full disk under a redirected output: say so, fail
        print(f"ndsweep: error: cannot write the output: {err.strerror or err}", file=sys.stderr)
        code = code or 2
    try:
        sys.stderr.flush()
    except OSError:
        pass
    os._exit(code)


if __name__ == "__main__":
    entry()
