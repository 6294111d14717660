"""Benchmarks of the sweep engine (run with `make bench`; not part of the tests).

1. Throughput: trajectories per second of the vmapped engine at several batch sizes, against
   a scipy `solve_ivp` (RK45) loop over the same equations (tests/reference.py, SI units,
   written separately in numpy), same tolerances, same events, same torques, in this run;
   and against a numba-compiled DOPRI5 peer (benchmarks/numba_peer.py) on the same work.
2. Start-up: `import jax` in a fresh process (and the ml_dtypes it loads); `--version`,
   `torque` and the fig7 study in fresh processes, cold, warm, and
   warm with every process tracing (no stored executables); a 16k-point climb map's warm
   end-to-end time against the numba peer's computing time for the same map.
3. Threshold searches in the lane pool against one design per lane (fig7, design_map, a
   discover fit), on the same designs, after checking that both find the same thresholds.
4. The friction model's cost against the rolling model's.
5. Peak memory (max RSS) of a 10^5-point climb map, against a 10^4-point one.

Writes results/benchmarks.json and prints a Markdown table.

    .venv/bin/python -m benchmarks.bench_sweep [--quick]
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import ndsweep
from tests import reference as ref

ROOT = Path(__file__).resolve().parents[1]
RTOL, ATOL = 1e-6, 1e-9  # both integrators, on the non-dimensional state


def scipy_loop(levels):
    """The baseline: scipy solve_ivp (RK45) on tests/reference.py's equations, one run per
    torque [N m], with the same tolerances (atol converted to SI) and the same events."""
    cart = ndsweep.load_cart(ROOT / "studies" / "paper_cart.toml")
    P = ref.Cart.of(cart)
    u = cart.units
    atol_si = ATOL * np.array(
        [1.0, u.to_si(1.0, "length"), u.to_si(1.0, "angular_rate"), u.to_si(1.0, "velocity")]
    )
    t0 = time.perf_counter()
    climbed = [
        bool(
            ref.simulate(
                P, 0.016, lambda t, lv=lv: lv, 3.0, rtol=RTOL, atol=atol_si, method="RK45"
            )["climbed"]
        )
        for lv in levels
    ]
    return dict(seconds_per_trajectory=(time.perf_counter() - t0) / len(levels), climbed=climbed)


def throughput(batches, n_scipy):
    cart = ndsweep.load_cart(ROOT / "studies" / "paper_cart.toml")
    h, horizon_s = 0.016, 3.0
    p = ndsweep.to_groups(cart, h)
    horizon = cart.units.to_nd(horizon_s, "time")
    rng = np.random.default_rng(0)

    # The engine's batched runs (what a climb map chunk calls: the lane pool, sharded over
    # the CPU cores); also without the energy stop, which the scipy loop does not have (a
    # like-for-like row).
    def engine(energy_stop):
        return ndsweep.SolverSettings(rtol=RTOL, atol=ATOL, energy_stop=energy_stop)

    def fn(levels, settings=engine(True)):
        n = levels.shape[0]
        batch = jax.tree.map(lambda x: np.full(n, x), p)
        return ndsweep.run_batch(batch, levels, np.full(n, horizon), settings, block=n)

    # The scipy loop on the same torques, in a child process: run in this process it leaves
    # the XLA engine measurably slower afterwards (about 2x, cause not yet known).
    levels = rng.uniform(3.0, 6.0, n_scipy)
    code = (
        "import json, sys; from benchmarks.bench_sweep import scipy_loop; "
        "print(json.dumps(scipy_loop(json.loads(sys.argv[1]))))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, json.dumps(levels.tolist())],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    base = json.loads(proc.stdout.strip().splitlines()[-1])
    scipy_per, climbed_scipy = base["seconds_per_trajectory"], base["climbed"]
    ours = fn(cart.units.to_nd(levels, "torque"))
    agree = float(np.mean(np.asarray(ours.climbed) == np.asarray(climbed_scipy)))
    rows = []
    runs = [(n, True) for n in batches] + [(batches[-1], False)]
    for n, energy_stop in runs:
        lv = cart.units.to_nd(rng.uniform(3.0, 6.0, n), "torque")
        chunk = engine(energy_stop)
        t0 = time.perf_counter()
        fn(lv, chunk)
        first = time.perf_counter() - t0
        reps = max(1, int(2048 / n))
        t0 = time.perf_counter()
        for _ in range(reps):
            fn(lv, chunk)
        per = (time.perf_counter() - t0) / (reps * n)
        rows.append(
            dict(
                batch=n,
                energy_stop=energy_stop,
                seconds_per_trajectory=per,
                trajectories_per_second=1 / per,
                speedup_vs_scipy=scipy_per / per,
                first_call_seconds=first,
            )
        )
        print(
            f"batch {n:5d}{'' if energy_stop else ' (no energy stop)'}: "
            f"{per * 1e3:8.3f} ms/trajectory, {scipy_per / per:7.1f}x scipy"
        )
    return dict(
        scipy_rk45_seconds_per_trajectory=scipy_per,
        scipy_runs=n_scipy,
        climbed_agreement_with_scipy=agree,
        rtol=RTOL,
        atol=ATOL,
        torque_range_Nm=[3.0, 6.0],
        step_height_m=h,
        horizon_s=horizon_s,
        rows=rows,
    )


def _threshold_rows(p, settings, peer):
    """One threshold (issue 11's "a single run or threshold"): ndsweep's lone search
    (`min_climb_torque_jit`: the bracket's top, then `iterations` halvings, each a run of
    the step horizon) against the same bisection over the peer's single runs, driven from
    Python on 1 thread. Both test the same levels, so they find the same threshold where
    every run's climbed flag agrees; checked to one halving (the levels can differ in the
    last bit: the static torque is computed by XLA on one side, by numpy on the other).
    ndsweep's also with the energy stop, as `ndsweep torque` runs it. Returns the check's
    figures and the three searches to time, each with its number of runs."""
    import numba

    from ndsweep.model.static import static_torque

    search = ndsweep.ThresholdSettings()
    t_static = float(static_torque(p.h_r, p.b_r, p.cx_b))
    horizon = float(search.step_horizon_for(p))
    runs = search.iterations + 1

    def peer_threshold():
        lo, hi = float(p.preload_mgb), search.bracket * t_static
        if not peer(np.array([hi]), horizon=horizon)[0][0]:
            return np.nan
        for _ in range(search.iterations):
            m = 0.5 * (lo + hi)
            if peer(np.array([m]), horizon=horizon)[0][0]:
                hi = m
            else:
                lo = m
        return hi

    def on_one_thread():
        numba.set_num_threads(1)
        try:
            return peer_threshold()
        finally:
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)

    with_stop = dataclasses.replace(settings, energy_stop=True)
    ours = float(ndsweep.min_climb_torque_jit(p, settings).torque)
    ours_stop = float(ndsweep.min_climb_torque_jit(p, with_stop).torque)
    theirs = on_one_thread()
    gap = max(abs(ours - theirs), abs(ours_stop - theirs)) / (search.tol * t_static)
    if not gap <= 1.01:
        raise AssertionError(f"thresholds disagree: {ours}, {ours_stop} against {theirs}")
    print(f"one threshold ({runs} runs): thresholds {ours:.10f}, {ours_stop:.10f} with the "
          f"energy stop, the peer's {theirs:.10f} (over m g b)")  # fmt: skip
    info = dict(
        runs=runs,
        torque=dict(ndsweep=ours, ndsweep_energy_stop=ours_stop, numba_peer=theirs),
        gap_in_halvings=gap,
    )
    variants = {
        f"ndsweep min_climb_torque_jit, one threshold, per run of its {runs}": (
            lambda: jax.block_until_ready(ndsweep.min_climb_torque_jit(p, settings)), runs),
        "the same, with the energy stop (as `ndsweep torque`)": (
            lambda: jax.block_until_ready(ndsweep.min_climb_torque_jit(p, with_stop)), runs),
        "numba peer, the same bisection, 1 thread, per run": (on_one_thread, runs),
    }  # fmt: skip
    return info, variants


def numba_comparison(n, singles):
    """ndsweep against the numba peer (benchmarks/numba_peer.py, adaptive DOPRI5, prange) on
    the same work: the paper cart at 16 mm, n step torques from 3 to 6 N m, 3 s, rtol 1e-6,
    atol 1e-9, energy stop off (the peer has none), the same start state, step cap and
    events. Before any timing, both must agree on every climbed flag and on t_top to 1e-5
    (relative); each side's error on t_top is measured against the peer at rtol 1e-10.
    Then: the marginal time per trajectory of a batch of n (ndsweep: run_batch over both
    cores; the peer on 2 threads and on 1), and of single runs (batch 1)."""
    import numba

    from benchmarks import numba_peer as nb
    from ndsweep.model.equilibrium import equilibrium

    cart = ndsweep.load_cart(ROOT / "studies" / "paper_cart.toml")
    u = cart.units
    p = ndsweep.to_groups(cart, 0.016)
    horizon = u.to_nd(3.0, "time")
    levels = u.to_nd(np.random.default_rng(2).uniform(3.0, 6.0, n), "torque")
    settings = ndsweep.SolverSettings(rtol=RTOL, atol=ATOL, energy_stop=False)
    q0, _ = equilibrium(p, float(p.efficiency * p.preload_mgb))
    y0 = np.array([float(q0[0]), float(q0[1]), 0.0, 0.0])
    d = p.as_dict()
    dtmax = settings.dtmax_fraction * 2 * np.pi / np.sqrt(max(d["K"], d["K_v"]))

    def peer(lv, rtol=RTOL, atol=ATOL, horizon=horizon):
        return nb.run_many(
            y0, nb.params(p), lv, horizon, rtol, atol, dtmax, settings.contact_hysteresis,
            settings.event_tol, settings.max_steps, settings.max_switches,
        )  # fmt: skip

    def ours(lv):
        batch = jax.tree.map(lambda x: np.full(lv.size, x), p)
        return ndsweep.run_batch(batch, lv, np.full(lv.size, horizon), settings, block=lv.size)

    climbed_p, top_p, steps_p = peer(levels)  # compiles
    run = ours(levels)  # compiles
    climbed_o, top_o = np.asarray(run.climbed), np.asarray(run.t_top)
    agree = bool(np.all(climbed_o == climbed_p))
    both = climbed_o & climbed_p
    rel = np.abs(top_o[both] - top_p[both]) / top_p[both]
    _, top_ref, _ = peer(levels, rtol=1e-10, atol=1e-13)
    err_o = np.abs(top_o[both] - top_ref[both]) / top_ref[both]
    err_p = np.abs(top_p[both] - top_ref[both]) / top_ref[both]
    # A few runs differ by more than 1e-5 in t_top: a grazing floor contact that one side's
    # step straddles (a crossing and a recrossing inside one step) and the other sees; the
    # tight reference says which side it was. The gate: every climbed flag equal, and t_top
    # within 1e-5 on at least 99 % of the climbing runs.
    within = float(np.mean(rel <= 1e-5))
    if not agree or within < 0.99:
        raise AssertionError(
            f"ndsweep and the numba peer disagree: climbed flags equal {agree}, t_top within "
            f"1e-5 on {100 * within:.1f} % of the runs"
        )
    top_rel = float(np.max(rel))

    def timed(fn, reps=3):
        best = np.inf
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            best = min(best, time.perf_counter() - t0)
        return best

    rows = [dict(side="ndsweep (run_batch, both cores)", seconds_per_trajectory=timed(
        lambda: ours(levels)) / n)]  # fmt: skip
    for threads in (2, 1):
        numba.set_num_threads(threads)
        rows.append(
            dict(
                side=f"numba DOPRI5 peer, {threads} thread{'s' if threads > 1 else ''}",
                seconds_per_trajectory=timed(lambda: peer(levels)) / n,
            )
        )
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    one = levels[:singles]
    inputs = [ndsweep.step_input(float(lv)) for lv in one]

    def peer_singles():
        numba.set_num_threads(1)
        try:
            return [peer(one[i : i + 1]) for i in range(singles)]
        finally:
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)

    # The single runs, small batches and a threshold: each a pass over the same runs (a
    # few to 15 ms), all timed in turn, seven rounds, the best of each: the machine's
    # speed drifts within seconds, and a row timed in a moment of its own could land in
    # another speed than its peer's row (one such run gave a batch of 4 6.9x and of 1
    # 4.5x the peer).
    variants = {
        "ndsweep, batch of 1": (lambda: [ours(one[i : i + 1]) for i in range(singles)], singles),
        "numba peer, batch of 1, 1 thread": (peer_singles, singles),
        "ndsweep, batch of 4": (lambda: ours(one[:4]), one[:4].size),
        "ndsweep, batch of 16": (lambda: ours(one[:16]), one[:16].size),
        "ndsweep simulate_jit (Python API), one run": (lambda: [jax.block_until_ready(
            ndsweep.simulate_jit(p, x, horizon, settings)) for x in inputs], singles),
    }  # fmt: skip
    threshold, searches = _threshold_rows(p, settings, peer)
    variants.update(searches)
    best = {}
    for fn, _ in variants.values():
        fn()  # compiles
    for _ in range(7):
        for name, (fn, count) in variants.items():
            t0 = time.perf_counter()
            fn()
            per = (time.perf_counter() - t0) / count
            best[name] = min(best.get(name, np.inf), per)
    rows += [dict(side=name, seconds_per_trajectory=best[name]) for name in variants]
    peer_single = best["numba peer, batch of 1, 1 thread"]
    peer2, peer1 = rows[1]["seconds_per_trajectory"], peer_single
    for r in rows:
        r["vs_numba_2_threads"] = peer2 / r["seconds_per_trajectory"]
        r["vs_numba_1_thread_single"] = peer1 / r["seconds_per_trajectory"]
        print(f"{r['side']:40s}: {r['seconds_per_trajectory'] * 1e3:8.4f} ms/trajectory")
    return dict(
        batch=n,
        threshold=threshold,
        climbed_agree=agree,
        climbed_fraction=float(np.mean(climbed_o)),
        t_top_max_relative_difference=top_rel,
        t_top_within_1e5_fraction=within,
        t_top_error_vs_rtol_1e10=dict(
            ndsweep=dict(
                median=float(np.median(err_o)),
                max=float(np.max(err_o)),
                runs_over_1e5=int(np.sum(err_o > 1e-5)),
            ),
            numba_peer=dict(
                median=float(np.median(err_p)),
                max=float(np.max(err_p)),
                runs_over_1e5=int(np.sum(err_p > 1e-5)),
            ),
        ),
        mean_steps=dict(ndsweep=float(np.mean(run.steps)), numba_peer=float(np.mean(steps_p))),
        rows=rows,
    )


def run_cli(args, env):
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "ndsweep.cli", *args], env=env, capture_output=True, text=True
    )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr)
    return wall


def child_peak_rss_mb(args, env):
    """Peak RSS of a child process, measured by a wrapper so that children don't mix."""
    code = (
        "import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True); "
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
    )
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", code, sys.executable, "-m", "ndsweep.cli", *args],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return int(out.stdout.strip().splitlines()[-1]) / 1024, time.perf_counter() - t0


def _median_wall(args, env, reps=3):
    return float(np.median([run_cli(args, env) for _ in range(reps)]))


def startup(tmp):
    """What a user waits for at the command line, in fresh processes: `--version`; a
    `torque` on the paper cart; the fig7 study; the demo's time series (`simulate`, no
    picture). Each cold (the first run of its command in a cache that the jobs share, in
    this order; each command's stored programs are its own), warm (the median of 3), and
    warm without stored executables (NDSWEEP_NO_STORE=1: every process traces, with the
    compilation cache still on: the engine before them)."""
    env = {**os.environ, "NDSWEEP_CACHE_DIR": str(tmp / "startup-cache")}
    no_store = {**env, "NDSWEEP_NO_STORE": "1"}
    cart = str(ROOT / "studies" / "paper_cart.toml")
    jobs = {
        "version": ["--version"],
        "torque": ["torque", "--cart", cart, "--step-height", "0.016"],
        "fig7": ["run", str(ROOT / "studies" / "fig7.toml"), "--out", str(tmp / "f7.parquet"),
                 "--no-progress", "--force"],
        "simulate": ["simulate", "--cart", cart, "--step-height", "0.016", "--torque", "3.93",
                     "--t-offset", "3.0", "--out", str(tmp / "run.parquet"), "--force"],
    }  # fmt: skip
    out = {}
    for name, args in jobs.items():
        cold = run_cli(args, env)
        row = dict(cold_seconds=cold, warm_seconds=_median_wall(args, env))
        if name != "version":
            row["warm_without_stored_seconds"] = _median_wall(args, no_store)
        out[name] = row
        print(f"start-up, {name}: " + ", ".join(f"{k} {v:.2f}" for k, v in row.items()))
    return out


def import_jax(reps=5):
    """`import jax` in a fresh process (the median of `reps`), and the ml_dtypes version
    that process loaded: every command that computes pays it (ml_dtypes 0.7 alone took 0.6
    to 0.9 s here)."""
    code = (
        "import time; t = time.perf_counter(); import jax; w = time.perf_counter() - t; "
        "import ml_dtypes; print(w, ml_dtypes.__version__)"
    )
    walls, version = [], None
    for _ in range(reps):
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(proc.stderr)
        wall, version = proc.stdout.split()
        walls.append(float(wall))
    out = dict(seconds=float(np.median(walls)), ml_dtypes=version)
    print(f"import jax: {out['seconds']:.2f} s (ml_dtypes {out['ml_dtypes']})")
    return out


def threshold_pool():
    """Threshold searches in the lane pool against one design per lane (the engine before
    the pool, `step_thresholds(pool=False)`) and against the pool without speculative
    levels (`speculate=0`), on the same designs in this run: the fig7 and design_map
    studies' grids, and a discover fit (`calibrate` of k_vertical to Table II, its step
    searches hinted as discover runs them, and in the pool without guesses). All must find
    the same thresholds and statuses first (the fit: the same fitted value). Seconds: the
    best of 3, warm (the fit: one, after a warm-up)."""
    from ndsweep.calibration import predict
    from ndsweep.engine.batch import step_thresholds

    def best(fn, reps=3):
        fn()  # compile / load
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return min(times)

    rows = []
    for name in ("fig7", "design_map"):
        st = ndsweep.load_study(ROOT / "studies" / f"{name}.toml")
        index = np.arange(st.n_points)
        p = st.groups_at(st.points(index), index.size)

        def job(pool, speculate=2, st=st, p=p):
            return step_thresholds(
                p, st.settings, st.thresholds, block=st.chunk_size, pool=pool, speculate=speculate
            )

        a, b, c = job(True), job(False), job(True, 0)
        same = all(
            np.array_equal(getattr(a, f), getattr(x, f), equal_nan=True)
            for f in ("torque", "lower", "status")
            for x in (b, c)
        )
        if not same:
            raise AssertionError(f"{name}: the pool and the plain engine disagree")
        rows.append(dict(job=f"{name} ({index.size} designs)", pool_seconds=best(lambda: job(True)),
                         plain_seconds=best(lambda: job(False)),
                         no_speculation_seconds=best(lambda: job(True, 0)),
                         same_thresholds=same))  # fmt: skip
    data, cart = ROOT / "studies" / "data" / "table2.csv", ROOT / "studies" / "paper_cart.toml"
    later = predict.step_thresholds_later

    def unhinted(*args, hint=None, **kwargs):
        return later(*args, **kwargs)

    def hinted_no_speculation(*args, **kwargs):
        return later(*args, speculate=0, **kwargs)

    def unhinted_no_speculation(*args, hint=None, **kwargs):
        return later(*args, speculate=0, **kwargs)

    def one_per_lane(*args, hint=None, block=None, **kwargs):
        # in blocks of 16, its best (the engine's before the pool): in discover's blocks of
        # 256 every lane of a round that asks for a few designs would run padding
        return later(*args, block=16, pool=False, **kwargs)

    # the fit's step searches: hinted in the pool (what discover runs), in the pool without
    # guesses, and one design per lane (which takes no guess)
    variants = {"hinted": later, "pool": unhinted, "plain": one_per_lane,
                "hinted_no_speculation": hinted_no_speculation,
                "pool_no_speculation": unhinted_no_speculation}  # fmt: skip
    fits = {}
    for name, fn in variants.items():
        predict.step_thresholds_later = fn
        try:
            fits[name] = best(lambda: ndsweep.calibrate(data, cart, ["k_vertical"]), reps=1)
            fits[f"value_{name}"] = ndsweep.calibrate(data, cart, ["k_vertical"]).fit.values[
                "k_vertical"
            ]
        finally:
            predict.step_thresholds_later = later
    for name in ("hinted", "pool"):
        same = all(
            fits[f"value_{v}"] == fits["value_plain"] for v in (name, f"{name}_no_speculation")
        )
        rows.append(dict(job=f"discover fit (calibrate k_vertical to Table II), {name}",
                         pool_seconds=fits[name], plain_seconds=fits["plain"],
                         no_speculation_seconds=fits[f"{name}_no_speculation"],
                         same_thresholds=same))  # fmt: skip
    for r in rows:
        r["speedup"] = r["plain_seconds"] / r["pool_seconds"]
        r["speculation_speedup"] = r["no_speculation_seconds"] / r["pool_seconds"]
        print(f"{r['job']:50s}: pool {r['pool_seconds']:.3f} s, without speculation "
              f"{r['no_speculation_seconds']:.3f} s ({r['speculation_speedup']:.2f}x), one design "
              f"per lane {r['plain_seconds']:.3f} s ({r['speedup']:.2f}x)")  # fmt: skip
    return rows


MAP_16K = """kind = "climb_map"
title = "16k-point climb map"
[base]
cart = "{cart}"
[grid]
h_r = {{linspace = [0.04, 0.44, 64]}}
T_ratio = {{linspace = [0.5, 1.1, 256]}}
[solver]
horizon_s = 3.0
[run]
chunk_size = 4096
"""


def climb_map_16k(tmp):
    """The warm end-to-end wall time of `ndsweep run` on a 16384-point climb map (the
    study's defaults: rtol 1e-7, atol 1e-9, the energy stop on), against the numba peer's
    computing time for the same 16384 runs (no energy stop: it has none; 2 threads, one
    `run_many` per h/r), after checking that they agree on the climbed flags; the two
    timed three times, alternated, the median of each."""
    import numba

    from benchmarks import numba_peer as nb
    from ndsweep.model.equilibrium import equilibrium
    from ndsweep.model.static import static_torque

    study = tmp / "map16k.toml"
    study.write_text(MAP_16K.format(cart=ROOT / "studies" / "paper_cart.toml"))
    out = tmp / "map16k.parquet"
    env = {**os.environ, "NDSWEEP_CACHE_DIR": str(tmp / "map-cache")}
    args = ["run", str(study), "--out", str(out), "--no-progress", "--force"]
    run_cli(args, env)  # cold: compiles and stores
    # like for like with the peer, which has no energy stop
    study_off = tmp / "map16k_off.toml"
    study_off.write_text(study.read_text().replace("[solver]", "[solver]\nenergy_stop = false"))
    args_off = ["run", str(study_off), "--out", str(tmp / "off.parquet"), "--no-progress",
                "--force"]  # fmt: skip
    run_cli(args_off, env)
    wall_off = _median_wall(args_off, env)
    df = ndsweep.load(out)
    st = ndsweep.load_study(study)
    s = st.settings
    horizon = float(st.thresholds.horizon)
    cart = ndsweep.load_cart(ROOT / "studies" / "paper_cart.toml")

    # the peer's inputs per design (its start state is ndsweep's equilibrium, as above),
    # made before the timing: the timed part is the peer's integration only
    designs = []
    for h_r in np.unique(df.h_r):
        p = ndsweep.to_groups(cart, float(h_r) * cart.wheel_radius)
        q0, _ = equilibrium(p, float(p.efficiency * p.preload_mgb))
        d = p.as_dict()
        designs.append((
            np.array([float(q0[0]), float(q0[1]), 0.0, 0.0]),
            nb.params(p),
            np.unique(df.T_ratio) * float(static_torque(p.h_r, p.b_r, p.cx_b)),
            s.dtmax_fraction * 2 * np.pi / np.sqrt(max(d["K"], d["K_v"])),
        ))  # fmt: skip

    def peer():
        climbed = []
        for y0, params, levels, dtmax in designs:
            c, _, _ = nb.run_many(
                y0, params, levels, horizon, s.rtol, s.atol, dtmax, s.contact_hysteresis,
                s.event_tol, s.max_steps, s.max_switches,
            )  # fmt: skip
            climbed.append(c)
        return np.concatenate(climbed)

    numba.set_num_threads(2)
    ours = df.sort_values(["h_r", "T_ratio"]).climbed.to_numpy()
    agree = float(np.mean(peer() == ours))
    if agree < 0.99:
        raise AssertionError(f"16k map: the peer agrees on only {100 * agree:.1f} % of the flags")
    # both timed three times, alternated (the machine drifts), the median of each
    walls, peers = [], []
    for _ in range(3):
        walls.append(run_cli(args, env))
        t0 = time.perf_counter()
        peer()
        peers.append(time.perf_counter() - t0)
    wall, peer_seconds = float(np.median(walls)), float(np.median(peers))
    off = ndsweep.load(tmp / "off.parquet").sort_values(["h_r", "T_ratio"]).climbed.to_numpy()
    agree_off = float(np.mean(off == ours))
    ratio = wall / peer_seconds
    print(f"16k climb map: ndsweep warm end to end {wall:.2f} s (energy stop off "
          f"{wall_off:.2f} s), numba peer computing {peer_seconds:.2f} s ({ratio:.2f}x), "
          f"flags agree {100 * agree:.2f} % ({100 * agree_off:.2f} % without)")  # fmt: skip
    return dict(points=len(df), ndsweep_warm_end_to_end_seconds=wall,
                ndsweep_warm_end_to_end_energy_stop_off_seconds=wall_off,
                numba_peer_compute_seconds=peer_seconds, ratio=ratio,
                ratio_energy_stop_off=wall_off / peer_seconds,
                climbed_agreement=agree, climbed_agreement_energy_stop_off=agree_off)  # fmt: skip


CLIMB = """kind = "climb_map"
title = "memory benchmark"
[base]
cart = "{cart}"
[grid]
h_r = {{linspace = [0.04, 0.44, {nh}]}}
T_ratio = {{linspace = [0.5, 1.1, 250]}}
[solver]
horizon_s = 3.0
[run]
chunk_size = 1024
"""


STATIC = """kind = "static"
title = "memory benchmark, static"
[base.groups]
cx_b = 0.45
[grid]
h_r = {{linspace = [0.01, 0.99, {nh}]}}
b_r = {{linspace = [2.5, 20.0, 1000]}}
[run]
chunk_size = 16384
"""


def memory(tmp, sizes, static_sizes):
    """Peak RSS of `ndsweep run` (a child process each) against the grid's size: climb maps
    (dynamic) and static studies; flat means the sweep holds a chunk, not the grid."""
    env = {**os.environ, "NDSWEEP_CACHE_DIR": str(tmp / "cache")}
    out = []
    cases = [("climb_map", n, CLIMB, n // 250) for n in sizes]
    cases += [("static", n, STATIC, n // 1000) for n in static_sizes]
    for kind, n, text, nh in cases:
        f = tmp / f"{kind}_{n}.toml"
        f.write_text(text.format(cart=ROOT / "studies" / "paper_cart.toml", nh=nh))
        rss, wall = child_peak_rss_mb(
            ["run", str(f), "--out", str(tmp / f"{kind}_{n}.parquet"), "--no-progress"], env
        )
        out.append(
            dict(
                kind=kind, points=n, peak_rss_MB=rss, wall_seconds=wall, seconds_per_point=wall / n
            )
        )
        print(f"{kind} {n} points: peak RSS {rss:.0f} MB, {wall:.0f} s")
    return out


def friction_cost(n):
    """The friction model's cost per trajectory against the rolling model's, on the same
    torques (3 to 6 N m, 16 mm, the paper cart with its wheel's J_w = 8e-4 kg m^2, 3 s),
    both without the energy stop (the friction model has none): no slip (mu = inf, through
    the friction model: it must agree with the rolling model on every climbed flag) and
    mu = 0.8 at corner and floor. Each timed three times, the cases alternated; the best of
    each."""
    cart = ndsweep.load_cart(ROOT / "studies" / "paper_cart.toml").replace(wheel_inertia=8e-4)
    u = cart.units
    p = ndsweep.to_groups(cart, 0.016)
    horizon = u.to_nd(3.0, "time")
    levels = u.to_nd(np.random.default_rng(1).uniform(3.0, 6.0, n), "torque")
    rolling = ndsweep.SolverSettings(rtol=RTOL, atol=ATOL, energy_stop=False)
    # what a study of these designs runs: no drive friction in them (`for_groups`)
    friction = ndsweep.SolverSettings(
        rtol=RTOL, atol=ATOL, energy_stop=False, contact="friction", drive_friction=False
    )
    assert rolling.for_groups(p.replace(mu_corner=0.8)) == friction
    cases = {
        "rolling": (p, rolling),
        "friction, mu = inf": (p, friction),
        "friction, mu = 0.8": (p.replace(mu_corner=0.8, mu_floor=0.8), friction),
    }
    out, calls = {}, {}
    for name, (groups, settings) in cases.items():
        batch = jax.tree.map(lambda x, groups=groups: np.full(n, x), groups)
        calls[name] = lambda batch=batch, settings=settings: ndsweep.run_batch(
            batch, levels, np.full(n, horizon), settings, block=n
        )
        run = calls[name]()  # compiles
        out[name] = dict(
            seconds_per_trajectory=np.inf,
            climbed_fraction=float(np.mean(run.climbed)),
            mean_steps=float(np.mean(run.steps)),
            climbed=np.asarray(run.climbed),
        )
    for _ in range(3):  # the cases alternated (the machine drifts), the best of each
        for name, call in calls.items():
            t0 = time.perf_counter()
            call()
            per = (time.perf_counter() - t0) / n
            out[name]["seconds_per_trajectory"] = min(out[name]["seconds_per_trajectory"], per)
    agree = float(np.mean(out["rolling"]["climbed"] == out["friction, mu = inf"]["climbed"]))
    base = out["rolling"]["seconds_per_trajectory"]
    rows = []
    for name, r in out.items():
        rows.append(
            dict(
                model=name,
                seconds_per_trajectory=r["seconds_per_trajectory"],
                cost_vs_rolling=r["seconds_per_trajectory"] / base,
                climbed_fraction=r["climbed_fraction"],
                mean_steps=r["mean_steps"],
            )
        )
        print(
            f"{name:20s}: {r['seconds_per_trajectory'] * 1e3:7.3f} ms/trajectory, "
            f"{r['seconds_per_trajectory'] / base:5.2f}x rolling, {r['mean_steps']:.0f} steps, "
            f"{100 * r['climbed_fraction']:.1f} % climb"
        )
    return dict(batch=n, climbed_agreement_no_slip=agree, rows=rows)


def main():
    quick = "--quick" in sys.argv
    ndsweep.configure()  # before the first JAX computation: one CPU device per core
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        result = dict(
            machine=dict(
                cpus=os.cpu_count(),
                platform=platform.platform(),
                jax=jax.__version__,
                device=str(jax.devices()[0]),
            ),
            throughput=throughput(
                [1, 16, 256, 2048] if not quick else [1, 64], 24 if not quick else 6
            ),
            numba_peer=numba_comparison(2048 if not quick else 64, 16 if not quick else 2),
            friction=friction_cost(2048 if not quick else 64),
            import_jax=import_jax(),
            startup=startup(tmp),
            climb_map_16k=climb_map_16k(tmp) if not quick else None,
            threshold_pool=threshold_pool(),
            memory=memory(
                tmp,
                [10_000, 100_000] if not quick else [2_500],
                [100_000, 1_000_000] if not quick else [10_000],
            ),
        )
    path = ROOT / "results" / "benchmarks.json"
    path.write_text(json.dumps(result, indent=2))
    t = result["throughput"]
    print(
        f"\n| batch | energy stop | ms / trajectory | trajectories / s | vs scipy RK45 loop "
        f"({t['scipy_rk45_seconds_per_trajectory'] * 1e3:.1f} ms / trajectory) |"
    )
    print("|---|---|---|---|---|")
    for r in t["rows"]:
        print(
            f"| {r['batch']} | {'on' if r['energy_stop'] else 'off'} | "
            f"{r['seconds_per_trajectory'] * 1e3:.3f} | "
            f"{r['trajectories_per_second']:.0f} | {r['speedup_vs_scipy']:.0f}x |"
        )
    print("\n| command | cold | warm | warm, every process tracing |\n|---|---|---|---|")
    for name, r in result["startup"].items():
        without = r.get("warm_without_stored_seconds")
        print(f"| {name} | {r['cold_seconds']:.2f} s | {r['warm_seconds']:.2f} s | "
              + (f"{without:.2f} s |" if without is not None else "- |"))  # fmt: skip
    imp = result["import_jax"]
    print(f"\nimport jax in a fresh process: {imp['seconds']:.2f} s (ml_dtypes {imp['ml_dtypes']})")
    print("\n| threshold job | lane pool | without speculation | one design per lane | "
          "speed-up vs one per lane | vs no speculation | same |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for r in result["threshold_pool"]:
        print(f"| {r['job']} | {r['pool_seconds']:.3f} s | {r['no_speculation_seconds']:.3f} s "
              f"| {r['plain_seconds']:.3f} s | {r['speedup']:.2f}x | "
              f"{r['speculation_speedup']:.2f}x | {r['same_thresholds']} |")  # fmt: skip
    nbr = result["numba_peer"]
    print(
        f"\n| same work, batch {nbr['batch']}, energy stop off | ms / trajectory | "
        "speed vs the numba peer on 2 threads | vs the peer's single run, 1 thread |"
    )
    print("|---|---|---|---|")
    for r in nbr["rows"]:
        print(
            f"| {r['side']} | {r['seconds_per_trajectory'] * 1e3:.4f} | "
            f"{r['vs_numba_2_threads']:.2f}x | {r['vs_numba_1_thread_single']:.2f}x |"
        )
    m = result.get("climb_map_16k")
    if m:
        ours, theirs = m["ndsweep_warm_end_to_end_seconds"], m["numba_peer_compute_seconds"]
        off = m["ndsweep_warm_end_to_end_energy_stop_off_seconds"]
        print(
            f"\n16k-point climb map: ndsweep warm end to end {ours:.2f} s ({off:.2f} s with "
            f"the energy stop off), numba peer computing {theirs:.2f} s; climbed flags agree "
            f"on {100 * m['climbed_agreement']:.2f} %"
        )
    eo, ep = (
        nbr["t_top_error_vs_rtol_1e10"]["ndsweep"],
        nbr["t_top_error_vs_rtol_1e10"]["numba_peer"],
    )
    print(
        f"climbed flags agree: {nbr['climbed_agree']}; t_top within 1e-5 on "
        f"{100 * nbr['t_top_within_1e5_fraction']:.2f} % "
        f"(max {nbr['t_top_max_relative_difference']:.1e}); "
        f"t_top error vs rtol 1e-10, median / max / runs over 1e-5: ndsweep {eo['median']:.1e} / "
        f"{eo['max']:.1e} / {eo['runs_over_1e5']}, peer {ep['median']:.1e} / {ep['max']:.1e} / "
        f"{ep['runs_over_1e5']}; steps per run: ndsweep {nbr['mean_steps']['ndsweep']:.0f}, "
        f"peer {nbr['mean_steps']['numba_peer']:.0f}"
    )
    f = result["friction"]
    print(
        f"\n| model (batch {f['batch']}, energy stop off) | ms / trajectory | cost vs rolling | "
        f"steps | climb |"
    )
    print("|---|---|---|---|---|")
    for r in f["rows"]:
        print(
            f"| {r['model']} | {r['seconds_per_trajectory'] * 1e3:.3f} | "
            f"{r['cost_vs_rolling']:.2f}x | {r['mean_steps']:.0f} | "
            f"{100 * r['climbed_fraction']:.1f} % |"
        )
    agree = 100 * f["climbed_agreement_no_slip"]
    print(f"no-slip friction model agrees with rolling on {agree:.1f} % of the climbed flags")
    for m in result["memory"]:
        print(
            f"{m['kind']}, {m['points']} points: peak RSS {m['peak_rss_MB']:.0f} MB, "
            f"{m['wall_seconds']:.0f} s"
        )
    print(f"wrote {path}")
    _ = resource  # (used by the child wrapper)


if __name__ == "__main__":
    main()
