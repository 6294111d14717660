"""Dynamics of the elastic-wheel model: conservation, events, scaling, batching, an
independent integrator, and the paper's Table II and Fig. 5/6."""

import math

import jax
import numpy as np
import pytest

import ndsweep
from ndsweep import SolverSettings, Status, simulate_jit, step_input

from . import reference as ref
from .helpers import H_HIGH, H_LOW, ref_cart

TIGHT = SolverSettings(rtol=1e-11, atol=1e-13)


@pytest.fixture(scope="session")
def undamped_trajectory(groups, horizon, cart):
    """16 mm, no damping, constant 3.9 N m: lifts off, lands, lifts off and climbs."""
    p = groups[H_HIGH].replace(D=0.0)
    return ndsweep.trajectory(p, step_input(3.9 / cart.units.torque), horizon, TIGHT)


def test_energy_conserved_across_switches(undamped_trajectory):
    df, run = undamped_trajectory
    assert bool(run.climbed) and int(run.n_switches) >= 3
    assert df["contact"].any() and (~df["contact"]).any()
    energy = df.E_kinetic + df.E_spring + df.E_gravity - df.torque * (df.alpha - df.theta)
    scale = abs(energy.iloc[0])
    assert df.E_kinetic.max() > 1e-3 * scale  # something really moved
    assert (energy - energy.iloc[0]).abs().max() / scale < 1e-6


def test_switches_are_located_on_the_floor(undamped_trajectory):
    df, run = undamped_trajectory
    assert float(run.max_switch_delta) < 1e-9
    # In the series: the rows where the regime changes sit at delta = 0.
    change = df.index[df["contact"].ne(df["contact"].shift()) & (df.index > 0)]
    assert len(change) == int(run.n_switches)
    assert df.delta[change].abs().max() < 1e-9
    assert (df.delta[df.contact] > -1e-9).all() and (df.delta[~df.contact] < 1e-9).all()


def test_bouncing_case_switches_many_times(groups, horizon, cart):
    p = groups[H_HIGH].replace(D=0.0)
    full = SolverSettings(energy_stop=False)
    run = simulate_jit(p, step_input(3.3 / cart.units.torque), horizon, full)
    assert int(run.status) == Status.OK and not bool(run.climbed)
    assert int(run.n_switches) > 2
    assert float(run.max_switch_delta) < 1e-9
    # Undamped, its energy stays below the barrier: the energy stop ends it at once.
    stopped = simulate_jit(p, step_input(3.3 / cart.units.torque), horizon)
    assert bool(stopped.energy_stop) and not bool(stopped.climbed)
    assert float(stopped.t_end) < float(run.t_end)


def test_preload_step_stays_at_rest(groups, horizon):
    p = groups[H_LOW]
    run = simulate_jit(p, step_input(p.preload_mgb), horizon)
    assert not bool(run.climbed) and int(run.n_switches) == 0
    assert int(run.status) == Status.OK


def test_equal_groups_give_equal_nondimensional_results(cart, groups, horizon):
    """A cart 1.7x larger, 3x heavier, on the Moon, built by hand with the same groups,
    integrated in SI units by the independent reference, lifts off and tops out at the
    same non-dimensional times as the paper cart and as ndsweep."""
    L, M, G = 1.7, 3.0, 1.62 / 9.81
    g2 = cart.gravity * G
    scaled = ndsweep.Cart(
        mass=cart.mass * M,
        wheelbase=cart.wheelbase * L,
        wheel_radius=cart.wheel_radius * L,
        cm_behind=cart.cm_behind * L,
        cm_above=cart.cm_above * L,
        pitch_inertia=cart.pitch_inertia * M * L**2,
        k_radial=cart.k_radial * M * G / L,
        k_vertical=cart.k_vertical * M * G / L,
        damping=cart.damping * M * math.sqrt(G / L),
        preload=cart.preload * M * G * L,
        gravity=g2,
    )
    p1, p2 = groups[H_HIGH], ndsweep.to_groups(scaled, H_HIGH * L)
    for n in ndsweep.GROUP_NAMES:
        assert float(getattr(p2, n)) == pytest.approx(float(getattr(p1, n)), rel=1e-12), n
    T = 4.2 / cart.units.torque  # non-dimensional step level
    outs = []
    for c, h in [(cart, H_HIGH), (scaled, H_HIGH * L)]:
        r = ref.simulate(ref_cart(c), h, lambda t, c=c: T * c.units.torque, horizon * c.units.time)
        outs.append((r["t_liftoff"] / c.units.time, r["t_top"] / c.units.time))
    ours = simulate_jit(p1, step_input(T), horizon)
    np.testing.assert_allclose(outs[0], outs[1], rtol=1e-6)
    np.testing.assert_allclose([float(ours.t_liftoff), float(ours.t_top)], outs[0], rtol=1e-4)


def test_vmap_equals_loop(groups, horizon):
    p = groups[H_HIGH]
    levels = np.array([0.03, 0.039, 0.0405, 0.046])
    designs = ndsweep.stack([p.replace(K=k) for k in (120.0, 146.0, 146.0, 300.0)])
    batched = jax.jit(jax.vmap(lambda q, lv: ndsweep.simulate(q, step_input(lv), horizon)))(
        designs, levels
    )
    for i, lv in enumerate(levels):
        q = jax.tree.map(lambda x, i=i: x[i], designs)
        one = simulate_jit(q, step_input(lv), horizon)
        for field in ("climbed", "status", "n_switches", "steps"):
            assert int(getattr(batched, field)[i]) == int(getattr(one, field)), field
        for field in ("t_end", "t_liftoff", "t_top", "max_compression", "max_mu_c", "min_F_N"):
            np.testing.assert_allclose(
                float(getattr(batched, field)[i]),
                float(getattr(one, field)),
                # Same steps (checked above); the values differ only by the round-off of
                # the vectorised evaluation, grown over the run (seen up to ~2e-8).
                rtol=1e-7,
                err_msg=field,
            )
    assert bool(batched.climbed.any()) and not bool(batched.climbed.all())


@pytest.mark.parametrize("h", [H_LOW, H_HIGH])
def test_min_torque_matches_independent_integrator(cart, min_torques, h):
    ours = float(min_torques[h].torque) * cart.units.torque
    static = cart.units.torque * float(
        ndsweep.static_torque(
            *(getattr(ndsweep.to_groups(cart, h), n) for n in ("h_r", "b_r", "cx_b"))
        )
    )
    theirs = ref.min_step_torque(
        ref_cart(cart), h, 3.0, cart.preload, 1.5 * static, tol=1e-4 * static
    )
    assert ours == pytest.approx(theirs, rel=1e-3)


@pytest.mark.parametrize("h, experiment", [(H_LOW, 2.67), (H_HIGH, 3.89)])
def test_table_ii_step_rows(cart, min_torques, h, experiment):
    th = min_torques[h]
    assert int(th.status) == Status.OK
    assert float(th.torque) * cart.units.torque == pytest.approx(experiment, abs=0.06)
    # the bracket really is tight: tolerance 1e-4 of the static torque
    assert float(th.torque - th.lower) < 1e-4 * 0.05


def test_fig5_lift_off_and_top_times(cart, groups, horizon, min_torques):
    """Paper Fig. 5/6: 0.73 -> 3.91 N m at 16 mm lifts off after 0.07 s and tops out after
    0.66 s. Compared at the minimum torque + 0.01 N m; the top time diverges at the
    threshold."""
    p = groups[H_HIGH]
    t_min = float(min_torques[H_HIGH].torque) * cart.units.torque
    tops = []
    for margin in (0.1, 0.01):
        run = simulate_jit(p, step_input((t_min + margin) / cart.units.torque), horizon)
        assert bool(run.climbed)
        tops.append(float(run.t_top) * cart.units.time)
        if margin == 0.01:
            assert float(run.t_liftoff) * cart.units.time == pytest.approx(0.07, abs=0.02)
            assert tops[-1] == pytest.approx(0.66, abs=0.15)
    at_threshold = float(min_torques[H_HIGH].run.t_top) * cart.units.time
    assert tops[0] < tops[1] < at_threshold
    assert at_threshold > 1.3 * tops[1]


def test_step_torque_at_start_needs_high_friction(min_torques):
    """docs/model.md: at the start of a step mu_c peaks far above 1."""
    assert float(min_torques[H_HIGH].run.max_mu_c) > 2.0


def test_clamped_floor_changes_threshold_little(cart, groups, horizon, min_torques):
    p = groups[H_HIGH].replace(clamp_floor=1.0)
    clamped = ndsweep.min_climb_torque_jit(p)
    diff = abs(float(clamped.torque) - float(min_torques[H_HIGH].torque)) * cart.units.torque
    assert diff < 0.01
    level = float(clamped.torque) + 0.01 / cart.units.torque
    df_c, _ = ndsweep.trajectory(p, step_input(level), horizon)
    df_u, _ = ndsweep.trajectory(groups[H_HIGH], step_input(level), horizon)
    assert df_c.Fy_floor.min() >= 0.0
    assert df_u.Fy_floor.min() < 0.0  # the paper's damper pulls just before lift-off


def test_slow_ramp_approaches_static_as_tire_stiffens(groups):
    p = groups[H_HIGH]
    static = float(ndsweep.static_torque(p.h_r, p.b_r, p.cx_b))
    rate = 0.002  # T/(m g b) per time unit: ~0.5 N m/s on the paper cart
    gaps = []
    for k in (146.0, 2000.0, 20000.0):
        q = p.replace(K=k, K_v=k * 1.6)
        th = ndsweep.ramp_threshold_jit(q, rate)
        assert int(th.status) == Status.OK
        gaps.append(abs(float(th.torque) - static) / static)
    assert gaps[0] > gaps[1] > gaps[2]
    assert gaps[2] < 0.01


def test_status_reports(groups, horizon, cart):
    p = groups[H_HIGH]
    # preload above the static torque: no rest state on the floor
    run = simulate_jit(p.replace(preload_mgb=0.06), step_input(0.07), horizon)
    assert ndsweep.STATUS_NAMES[int(run.status)] == "no_equilibrium"
    # a tall step and a hard step input: the tire would pull on the corner
    q = p.replace(h_r=0.7)
    run = simulate_jit(
        q, step_input(2.0 * float(ndsweep.static_torque(q.h_r, q.b_r, q.cx_b))), horizon
    )
    assert ndsweep.STATUS_NAMES[int(run.status)] == "corner_separation"
    assert float(run.min_F_N) < 0
    # switch budget
    few = SolverSettings(max_switches=2, energy_stop=False)
    run = simulate_jit(p.replace(D=0.0), step_input(3.3 / cart.units.torque), horizon, settings=few)
    assert ndsweep.STATUS_NAMES[int(run.status)] == "too_many_switches"


def test_batched_threshold_equals_single(groups, min_torques):
    """The batched engine (vmapped, split over the devices, blocks of 2 padded) gives each
    design's single-design threshold."""
    hs = sorted(groups) + [H_HIGH]  # three designs: a padded second block
    batched = ndsweep.step_thresholds(ndsweep.stack([groups[h] for h in hs]), block=2)
    for i, h in enumerate(hs):
        assert float(batched.torque[i]) == pytest.approx(float(min_torques[h].torque), rel=1e-12)
        assert int(batched.status[i]) == int(min_torques[h].status)


def test_custom_torque_profile(groups, horizon, cart):
    p = groups[H_HIGH]
    level = 4.2 / cart.units.torque
    a = simulate_jit(p, step_input(level), horizon)
    # any JAX function of time works, as a pytree callable
    custom = jax.tree_util.Partial(lambda lv, t: lv + 0.0 * t, level)
    b = simulate_jit(p, custom, horizon)
    assert float(b.t_top) == pytest.approx(float(a.t_top), rel=1e-12)
    # a time-varying one: a linear ramp written by hand equals the built-in ramp
    rate = 0.01
    hand = jax.tree_util.Partial(lambda r, p0, t: p0 + r * t, rate, p.preload_mgb)
    c = simulate_jit(p, hand, 20.0)
    d = simulate_jit(p, ndsweep.ramp_input(p.preload_mgb, rate), 20.0)
    assert bool(c.climbed)
    assert float(c.liftoff_torque) == pytest.approx(float(d.liftoff_torque), rel=1e-12)


def test_a_trajectory_runs_one_segment_program(groups, horizon, cart):
    """Every segment of a time series, the first one too, runs one stored program (the
    start state's scalars were weakly typed, the segments' results not: the first segment
    compiled a program of its own, one compile more for every `ndsweep simulate`). Its
    start is computed as `simulate_jit` computes it (before, eagerly: the equilibrium came
    out a few ulps apart), so the series' run is `simulate_jit`'s, bit for bit."""
    from ndsweep.engine import stored

    stored.clear("trajectory_segment", stored=False)
    level = 4.5 / cart.units.torque
    df, run = ndsweep.trajectory(groups[H_HIGH], step_input(level), horizon)
    assert bool(run.climbed) and int(run.n_switches) >= 1  # several segments ran
    assert len([k for k in stored._loaded if k[0] == "trajectory_segment"]) == 1
    to_horizon = SolverSettings(energy_stop=False)
    alone = simulate_jit(groups[H_HIGH], step_input(level), horizon, to_horizon)
    for field in ("t_top", "t_liftoff", "max_compression", "min_F_N", "steps"):
        assert float(getattr(run, field)) == float(getattr(alone, field)), field
    assert float(df.t.iloc[-1]) == float(alone.t_top)


def test_one_derived_program_serves_series_of_any_length(groups, horizon, cart):
    """A series' derived columns run as one stored program on blocks of 256 rows, the last
    padded (before: a program of its own traced in every process, for each length). A run
    that does not climb (its series of several blocks) and the same run to a shorter
    horizon (fewer blocks, padded elsewhere): one program for both, and the rows they share
    are the same to the last bit, so no padding row leaks in and no row's numbers depend
    on the series' length."""
    import pandas as pd

    from ndsweep.engine import stored

    stored.clear("trajectory_derived", stored=False)
    p, level = groups[H_HIGH], step_input(3.3 / cart.units.torque)
    long, run = ndsweep.trajectory(p, level, horizon)
    short, _ = ndsweep.trajectory(p, level, horizon * 0.6)
    assert not bool(run.climbed) and len(long) > 2 * 256 and 256 < len(short) < len(long)
    assert len([k for k in stored._loaded if k[0] == "trajectory_derived"]) == 1
    n = len(short) - 1  # its last row ends at its own horizon
    assert float(short.t.iloc[-1]) == pytest.approx(horizon * 0.6, rel=1e-12)
    pd.testing.assert_frame_equal(short.iloc[:n], long.iloc[:n], check_exact=True)
    assert float(long.t.iloc[-1]) == pytest.approx(horizon, rel=1e-12)  # the last row is real


def test_the_derived_columns_keep_every_row_and_only_those(groups, cart):
    """The blocks of 256 rows, their padding dropped: for 0, 1, 256, 257 and 600 rows of
    states (a wheel rolling over the corner, in and out of floor contact), every column has
    exactly the rows given, in their order, and agrees with the same function vmapped over
    exactly those rows (a program of another size may differ in the last bits)."""
    from ndsweep.engine import trajectory as tr

    p = groups[H_HIGH]
    level = step_input(4.0 / cart.units.torque)
    rng = np.random.default_rng(7)
    plain = jax.jit(tr._derived_rows, static_argnames="friction")
    for n in (0, 1, 256, 257, 600):
        t = np.sort(rng.uniform(0.0, 5.0, n))
        y = np.column_stack([rng.uniform(1.7, 2.4, n), rng.uniform(0.0, 0.05, n),
                             rng.normal(0, 1, n), rng.normal(0, 0.1, n)])  # fmt: skip
        flags = np.column_stack([rng.integers(0, 2, n), np.zeros(n, int), np.zeros(n, int)])
        got = tr._derived_columns(t, y, flags, p, level, friction=False)
        want = plain(t, y, flags[:, 0].astype(bool), flags[:, 1], flags[:, 2], p, level,
                     friction=False)  # fmt: skip
        assert set(got) == set(want)
        for name, column in got.items():
            assert column.shape[0] == n, (n, name)
            np.testing.assert_allclose(column, np.asarray(want[name]), rtol=1e-12, atol=1e-14,
                                       err_msg=f"{n} rows: {name}")  # fmt: skip
        np.testing.assert_array_equal(got["t"], t)  # the rows in their order
