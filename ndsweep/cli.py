"""The `ndsweep` command line: a thin layer over the Python API.

User mistakes (bad files, impossible carts, bad arguments) print one line, `ndsweep: error:
...`, and exit with code 2; no traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys

from ._errors import UserError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, instead of usage + message
        raise UserError(f"{self.prog}: error: {message}")


def _positive(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def _number(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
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
        help="simulated time after the input starts [s] (default: 3 s for a step; "
        "for a ramp, until it passes 1.5x the static torque, plus settling)",
    )
    p.add_argument(
        "--clamp-floor",
        action="store_true",
        help="clamp the floor spring-damper force at zero (it cannot pull)",
    )
    p.add_argument("--rtol", type=_positive, default=1e-7, help="solver rtol (default 1e-7)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="ndsweep",
        description="Step-climbing dynamics of a cart with deformable wheels (JAX/diffrax).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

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
        default=1e-4,
        help="bisection tolerance, relative to the static torque (default 1e-4)",
    )
    p.add_argument(
        "--margin",
        type=_number,
        default=0.01,
        help="times are reported at the minimum torque plus this [N m] "
        "(default 0.01; at the threshold itself the top time diverges)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser(
        "simulate",
        help="one run, saved as a time series",
        description="Simulate one design and write its time series (SI units) "
        "to Parquet, optionally with a Fig. 4-6-style picture.",
    )
    _add_design_args(p)
    p.add_argument("--torque", type=_number, help="step level T_f [N m] (step input)")
    p.add_argument("--out", required=True, help="output Parquet file")
    p.add_argument("--plot", help="output PNG picture")
    p.add_argument(
        "--t-offset",
        type=_number,
        default=0.0,
        help="add this to the time axis [s] (the paper steps the torque at 3 s)",
    )
    p = sub.add_parser(
        "run",
        help="run a sweep study, write its Parquet results",
        description="Run a study file (TOML): every grid point in jitted, "
        "vmapped chunks, saved as they finish; --resume continues "
        "an interrupted run.",
    )
    p.add_argument("study", help="study file (TOML)")
    p.add_argument("--out", help="result file (default: results/<study name>.parquet)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run, redoing only unfinished chunks",
    )
    p.add_argument(
        "--restart",
        action="store_true",
        help="discard the saved chunks of an interrupted run and start again",
    )
    p.add_argument("--plot", help="also draw the result's picture to this PNG")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")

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

    for name, help_, desc in (
        (
            "calibrate",
            "fit cart parameters to measured thresholds",
            "Fit the --free cart parameters (bounded weighted least squares, from a coarse "
            "grid) to a measured-data file and write the fitted cart with 1-sigma "
            "uncertainties as comments.",
        ),
        (
            "discover",
            "find, name and add the effect missing from the model",
            "Calibrate the baseline, report where it disagrees with the data, fit every "
            "candidate effect, decide (none / the effect's name / ambiguous), write the "
            "augmented cart and a report (report.json, report.md, before_after.png).",
        ),
    ):
        p = sub.add_parser(name, help=help_, description=desc)
        p.add_argument("data", help="measured data (CSV or Parquet, one row per condition)")
        p.add_argument("--cart", required=True, help="cart file (TOML, SI units)")
        p.add_argument(
            "--free",
            default="k_vertical" if name == "discover" else None,
            required=name == "calibrate",
            help="comma-separated cart keys to fit"
            + (" (default: k_vertical)" if name == "discover" else ", e.g. k_vertical,k_radial"),
        )
        p.add_argument("--sd", type=_positive, help="torque sd [N m] for rows without one")
        if name == "discover":
            p.add_argument(
                "--effects",
                help="comma-separated candidate effects (default: the whole library)",
            )
            p.add_argument("--out", required=True, help="output folder")
        else:
            p.add_argument("--out", required=True, help="output cart file (TOML)")
    return parser


def _keys(text, what):
    keys = [k.strip() for k in text.split(",") if k.strip()]
    if not keys:
        raise UserError(f"{what}: give at least one name")
    if len(set(keys)) != len(keys):
        raise UserError(f"{what}: a name is given twice")
    return keys


def _fit_table(fit) -> str:
    return ", ".join(
        f"{k} = {fit.values[k]:.5g} +- {fit.sigmas[k]:.2g} {p.unit}"
        for k, p in zip(fit.values, fit.params, strict=True)
    )


def cmd_calibrate(args) -> int:
    from ._cart import load_cart
    from ._data import read_measurements
    from ._discover import fit, make_param
    from ._report import write_cart

    cart = load_cart(args.cart)
    free = _keys(args.free, "--free")
    for k in free:
        make_param(cart, k)  # names a bad key before anything runs
    rows = read_measurements(args.data, cart, args.sd)
    f = fit(rows, cart, free)
    fitted = cart.replace(**f.values)
    header = [
        f"Calibrated by `ndsweep calibrate {args.data}` from {args.cart}: {', '.join(free)}",
        f"fitted to {f.n} rows; chi2 {f.chi2:.2f} on {f.dof} dof; RMS z {f.gap:.2f}.",
    ]
    write_cart(args.out, fitted, f.sigmas, header)
    print(f"{_fit_table(f)}; chi2 {f.chi2:.2f} on {f.dof} dof, RMS z {f.gap:.2f}")
    for r, sim, z in zip(rows.itertuples(), f.simulated, f.z, strict=True):
        print(f"  {r.label:28s} measured {r.torque_Nm:7.3f}  simulated {sim:7.3f}  z {z:+6.2f}")
    print(f"wrote {args.out}")
    return 0


def cmd_discover(args) -> int:
    from pathlib import Path

    from ._cart import load_cart
    from ._data import read_measurements
    from ._discover import discover, make_param
    from ._report import write_cart, write_report
    from .effects import get_effect

    cart = load_cart(args.cart)
    free = _keys(args.free, "--free")
    for k in free:
        make_param(cart, k)
    effects = _keys(args.effects, "--effects") if args.effects else None
    for e in effects or []:
        get_effect(e)
    rows = read_measurements(args.data, cart, args.sd)
    rep, base, after = discover(rows, cart, free, effects, log=lambda m: print(m, flush=True))
    out = Path(args.out)
    name = Path(args.data).name
    write_report(out, rep, name)
    header = [f"Calibrated baseline by `ndsweep discover {args.data}` from {args.cart}."]
    write_cart(out / "cart_baseline.toml", cart.replace(**base.values), base.sigmas, header)
    header = [
        f"Augmented by `ndsweep discover {args.data}` from {args.cart}: "
        f"named effect {rep['named_effect']} ({rep['reason']})."
    ]
    write_cart(out / "cart_augmented.toml", cart.replace(**after.values), after.sigmas, header)
    print(f"named effect: {rep['named_effect']} ({rep['reason']})")
    print(
        f"gap (RMS z): {rep['gap_before']:.2f} -> {rep['gap_after']:.2f}; "
        f"cross-validated: {rep['gap_before_cv']:.2f} -> {rep['gap_after_cv']:.2f}"
    )
    print(f"wrote {out}/report.json, report.md, before_after.png, cart_augmented.toml")
    return 0


def cmd_run(args) -> int:
    from pathlib import Path

    from ._study import load_study
    from ._sweep import run_study

    study = load_study(args.study)
    out = Path(args.out) if args.out else Path("results") / (Path(args.study).stem + ".parquet")
    df = run_study(
        study, out, resume=args.resume, restart=args.restart, progress=not args.no_progress
    )
    counts = df["status"].value_counts().to_dict() if "status" in df else {}
    print(f"wrote {out} ({len(df)} rows" + (f"; status {counts}" if counts else "") + ")")
    if args.plot:
        from ._io import read_metadata
        from ._plot import plot_result

        plot_result(df, read_metadata(out), args.plot)
        print(f"wrote {args.plot}")
    return 0


def cmd_plot(args) -> int:
    from pathlib import Path

    from ._io import load
    from ._plot import plot_result

    df = load(args.result)
    meta = df.attrs["ndsweep"]
    if meta.get("kind") not in ("min_torque", "climb_map", "static"):
        raise UserError(f"{args.result}: not a study result (kind {meta.get('kind')!r})")
    out = args.out or str(Path(args.result).with_suffix(".png"))
    plot_result(df, meta, out, x=args.x, y=args.y, hue=args.hue)
    print(f"wrote {out}")
    return 0


def _design(args):
    from ._cart import load_cart, parse_set_options, to_groups
    from ._integrate import SolverSettings

    cart = load_cart(args.cart, parse_set_options(args.set))
    groups = to_groups(cart, args.step_height, clamp_floor=args.clamp_floor)
    if args.input == "ramp" and args.ramp_rate is None:
        raise UserError("--input ramp needs --ramp-rate [N m/s]")
    settings = SolverSettings(rtol=args.rtol, atol=args.rtol * 1e-2)
    return cart, groups, settings


def _horizon(args, cart, groups, rate_nd):
    from ._thresholds import ramp_horizon

    if args.horizon is not None:
        return args.horizon / cart.time_unit
    if args.input == "ramp":
        return float(ramp_horizon(groups, rate_nd))
    return 3.0 / cart.time_unit


def _ramp_rate_nd(args, cart):
    return None if args.ramp_rate is None else args.ramp_rate * cart.time_unit / cart.torque_unit


def cmd_torque(args) -> int:
    from ._inputs import step_input
    from ._integrate import STATUS_NAMES, simulate_jit
    from ._static import static_torque
    from ._thresholds import min_climb_torque_jit, ramp_threshold_jit

    cart, p, settings = _design(args)
    tu, su = cart.torque_unit, cart.time_unit
    rate = _ramp_rate_nd(args, cart)
    horizon = _horizon(args, cart, p, rate)
    t_static = float(static_torque(p.h_r, p.b_r, p.cx_b)) * tu
    if args.input == "step":
        th = min_climb_torque_jit(p, horizon, settings=settings, rel_tol=args.tol)
        t_min = float(th.torque) * tu
        t_run = t_min + args.margin
        run = simulate_jit(p, step_input(t_run / tu), horizon, settings=settings)
    else:
        th = ramp_threshold_jit(p, rate, horizon, settings=settings)
        t_min = float(th.torque) * tu
        t_run = None
        run = th.run
    out = {
        "input": args.input,
        "step_height_m": args.step_height,
        "static_torque_Nm": t_static,
        "min_torque_Nm": t_min,
        "torque_for_times_Nm": t_run,
        "t_liftoff_s": float(run.t_liftoff) * su,
        "t_top_s": float(run.t_top) * su,
        "max_mu_c": float(run.max_mu_c),
        "min_F_N_N": float(run.min_F_N) * cart.mass * cart.gravity,
        "status": STATUS_NAMES[int(th.status)],
        "groups": p.as_dict(),
    }
    if args.input == "ramp":
        out["ramp_rate_Nm_s"] = args.ramp_rate
    if args.json:
        print(
            json.dumps(
                {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in out.items()}
            )
        )
        return 0
    name = cart.name or args.cart
    print(
        f"{name}: step {1e3 * args.step_height:.2f} mm (h/r = {p.as_dict()['h_r']:.4f}), "
        f"{args.input} input" + (f" at {args.ramp_rate} N m/s" if rate else "")
    )
    print(f"  static torque (rigid wheel)  {t_static:8.4f} N m")
    label = "minimum step torque" if args.input == "step" else "ramp threshold"
    print(f"  {label:<28} {t_min:8.4f} N m   status {out['status']}")
    at = f"at {t_run:.4f} N m" if t_run is not None else "in the ramp run"
    print(
        f"  {at}: lift-off {out['t_liftoff_s']:.3f} s, top {out['t_top_s']:.3f} s "
        f"after the input starts, max mu_c {out['max_mu_c']:.2f}"
    )
    return 0


def cmd_simulate(args) -> int:
    from ._inputs import ramp_input, step_input
    from ._integrate import STATUS_NAMES
    from ._io import write_parquet
    from ._trajectory import trajectory, trajectory_to_si

    cart, p, settings = _design(args)
    tu = cart.torque_unit
    rate = _ramp_rate_nd(args, cart)
    if args.input == "step":
        if args.torque is None:
            raise UserError("--input step needs --torque [N m]")
        inp = step_input(args.torque / tu)
    else:
        inp = ramp_input(p.preload_mgb, rate)
    horizon = _horizon(args, cart, p, rate)
    df, run = trajectory(p, inp, horizon, settings)
    si = trajectory_to_si(df, cart, t_offset=args.t_offset)
    meta = {
        "kind": "trajectory",
        "cart": cart.to_dict(),
        "step_height_m": args.step_height,
        "input": args.input,
        "torque_Nm": args.torque,
        "ramp_rate_Nm_s": args.ramp_rate,
        "groups": p.as_dict(),
        "settings": dataclasses.asdict(settings),
        "climbed": bool(run.climbed),
        "status": STATUS_NAMES[int(run.status)],
    }
    write_parquet(si, args.out, meta)
    su = cart.time_unit
    print(
        f"wrote {args.out} ({len(si)} rows): climbed {bool(run.climbed)}, "
        f"status {meta['status']}, lift-off {float(run.t_liftoff) * su:.3f} s, "
        f"top {float(run.t_top) * su:.3f} s, switches {int(run.n_switches)}"
    )
    if args.plot:
        from ._plot import plot_trajectory

        what = (
            f"step {args.torque:.2f} N m"
            if args.input == "step"
            else f"ramp {args.ramp_rate} N m/s"
        )
        plot_trajectory(
            si,
            args.plot,
            title=f"{cart.name or args.cart}: h = {1e3 * args.step_height:.2f} mm, {what}",
        )
        print(f"wrote {args.plot}")
    return 0


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
        commands = {
            "torque": cmd_torque,
            "simulate": cmd_simulate,
            "run": cmd_run,
            "plot": cmd_plot,
            "calibrate": cmd_calibrate,
            "discover": cmd_discover,
        }
        return commands[args.command](args)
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


if __name__ == "__main__":
    sys.exit(main())
