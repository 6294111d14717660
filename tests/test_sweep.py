"""The sweep engine: study files, one compile per study, resumable chunks, Parquet results,
plots, and the paper's Fig. 7 trends."""

import json

import jax
import numpy as np
import pandas as pd
import pytest

import ndsweep
from ndsweep.cli import main
from ndsweep.engine import stored
from ndsweep.engine.batch import TRACE_COUNT, stack
from ndsweep.study.spec import load_study
from ndsweep.study.store import parts_dir
from ndsweep.study.sweep import run_study

from .helpers import CLIMB_STUDY, ROOT, assert_png, data_lines, one_line_error


@pytest.fixture
def climb_study(tmp_path):
    f = tmp_path / "climb.toml"
    f.write_text(CLIMB_STUDY.format(cart=ROOT / "studies" / "paper_cart.toml"))
    return f


@pytest.fixture(scope="session")
def fig7_small(tmp_path_factory):
    """A reduced Fig. 7 study: min step torque vs h/r for a soft, the paper's and a hard K."""
    text = (ROOT / "studies" / "fig7.toml").read_text()
    text = text.replace('cart = "paper_cart.toml"', f'cart = "{ROOT}/studies/paper_cart.toml"')
    text = text.replace("h_r = {linspace = [0.04, 0.44, 11]}", "h_r = [0.06, 0.15, 0.3, 0.44]")
    text = text.replace("K = [40, 146, 500, 2000]", "K = [80, 146, 1000]")
    # 12 points: six chunks, each a share of 2, that of table2's chunks (one program)
    text = text.replace("chunk_size = 64", "chunk_size = 2")
    d = tmp_path_factory.mktemp("fig7")
    f = d / "fig7.toml"
    f.write_text(text)
    study = load_study(f)
    # Its run must trace exactly once, for six chunks: with a store of its own, so that it
    # loads no program stored by the other tests or by an earlier run of the suite (the
    # compilation cache still serves the compile)
    real = stored.store_dir
    stored.store_dir = lambda: d / "store"
    stored.clear("step_thresholds", stored=False)
    try:
        before = TRACE_COUNT["step_thresholds"]
        df = run_study(study, d / "fig7.parquet", progress=False)
        traces = TRACE_COUNT["step_thresholds"] - before
    finally:
        stored.store_dir = real
        stored.clear("step_thresholds", stored=False)  # its programs are the private store's
    assert list((d / "store").glob("step_thresholds-*.exported"))  # it did store them
    return df, traces, d / "fig7.parquet"


def test_fig7_trends_match_the_paper(fig7_small):
    df, _, _ = fig7_small
    ok = df[df.status.isin(["ok", "corner_separation"])]
    assert len(ok) >= 10
    # dynamic minimum torque below the static one everywhere
    assert (ok.min_torque_mgb < ok.static_torque_mgb).all()
    red = ok.assign(reduction=1 - ok.min_torque_mgb / ok.static_torque_mgb)
    table = red.pivot_table(index="h_r", columns="K", values="reduction")
    # largest reduction at the smallest h/r and the softest K
    assert table.stack().idxmax() == (table.index.min(), table.columns.min())
    # the reduction shrinks with h/r for every K, and grows as the tire softens
    for k in table.columns:
        assert table[k].is_monotonic_decreasing
    for h in table.index:
        assert table.loc[h].is_monotonic_decreasing
    # at the largest h/r the curves approach the static curve from below
    top = table.loc[table.index.max()]
    assert (top > 0).all() and (top < 0.15).all()
    assert (top < table.loc[table.index.min()]).all()


def test_study_compiles_once_for_many_chunks(climb_study, tmp_path):
    study = load_study(climb_study)
    # 3 chunks of 4: each runs design by design, in simulate_jit's program
    assert study.n_points == 9 and study.chunk_size == 4
    stored.clear("simulate")  # so that the first run must trace
    before = TRACE_COUNT["simulate"]
    df = run_study(study, tmp_path / "a.parquet", progress=False)
    assert TRACE_COUNT["simulate"] - before == 1
    run_study(study, tmp_path / "b.parquet", progress=False)
    assert TRACE_COUNT["simulate"] - before == 1
    assert len(df) == 9


def test_min_torque_study_traced_once(fig7_small):
    df, traces, _ = fig7_small
    assert len(df) == 12  # six chunks of 2
    assert traces == 1


def test_a_study_of_step_and_ramp_inputs_keeps_every_row(tmp_path, cart):
    # chunks of the two input types have different columns (a ramp's rate): the result
    # file is their union, null where a chunk has no such column
    text = (ROOT / "studies" / "table2.toml").read_text()
    text = text.replace('cart = "paper_cart.toml"', f'cart = "{ROOT}/studies/paper_cart.toml"')
    # (its own chunks of 2: a chunk of steps, then one of ramps; the programs are those of
    # the shipped table2's points)
    f = tmp_path / "t2.toml"
    f.write_text(text)
    df = run_study(load_study(f), tmp_path / "t2.parquet", progress=False)
    back = ndsweep.load(tmp_path / "t2.parquet")
    assert list(back.input) == ["step", "step", "ramp", "ramp"] and len(df) == 4
    assert back.ramp_rate_Nm_s.isna().tolist() == [True, True, False, False]
    np.testing.assert_allclose(back.ramp_rate_Nm_s[2:], 1.0, rtol=1e-12)
    # as in the paper's Table II, a step climbs with less torque than a slow ramp (the
    # tire's stored energy helps it)
    step = back[back.input == "step"].min_torque_Nm.to_numpy()
    ramp = back[back.input == "ramp"].min_torque_Nm.to_numpy()
    assert np.all(np.isfinite(step)) and np.all(ramp > step)
    pd.testing.assert_frame_equal(df.reset_index(drop=True), back.reset_index(drop=True))


def test_climb_map_matches_single_runs(climb_study, tmp_path, cart):
    df = run_study(load_study(climb_study), tmp_path / "c.parquet", progress=False)
    horizon = 3.0 / cart.units.time
    for _, row in df.iterrows():
        p = ndsweep.to_groups(cart, row.step_height_m)
        r = ndsweep.simulate_jit(p, ndsweep.step_input(row.T_mgb), horizon)
        assert bool(r.climbed) == row.climbed
        assert row.torque_Nm == pytest.approx(row.T_ratio * row.static_torque_Nm, rel=1e-12)
    # more torque never climbs less
    for _, g in df.groupby("h_r"):
        assert g.sort_values("T_ratio").climbed.is_monotonic_increasing
    assert df.climbed.any() and not df.climbed.all()


def test_interrupted_sweep_resumes_to_the_same_result(climb_study, tmp_path):
    study = load_study(climb_study)
    full = run_study(study, tmp_path / "full.parquet", progress=False)
    out = tmp_path / "cut.parquet"

    def stop_after_first(i):
        if i == 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study(study, out, progress=False, on_chunk=stop_after_first)
    assert not out.exists()
    assert len(list(parts_dir(out).glob("chunk_*.parquet"))) == 1
    # without --resume the saved work is not thrown away silently
    with pytest.raises(ndsweep.UserError, match="--resume"):
        run_study(study, out, progress=False)
    done = []
    resumed = run_study(study, out, resume=True, progress=False, on_chunk=done.append)
    assert done == [1, 2]  # only the unfinished chunks
    pd.testing.assert_frame_equal(resumed, full)
    assert not parts_dir(out).exists()


def test_parquet_schema_and_metadata(climb_study, tmp_path):
    out = tmp_path / "r.parquet"
    run_study(load_study(climb_study), out, progress=False)
    df = pd.read_parquet(out)  # plain pandas works
    for col in (
        *ndsweep.GROUP_NAMES,
        "T_mgb",
        "T_ratio",
        "static_torque_mgb",
        "status",
        "climbed",
        "t_liftoff",
        "t_top",
        "n_switches",
        "max_compression",
        "max_mu_c",
        "min_F_N",
        "steps",
        "step_height_m",
        "torque_Nm",
        "static_torque_Nm",
        "t_liftoff_s",
        "t_top_s",
        "min_F_N_N",
        "k_radial_N_m",
    ):
        assert col in df.columns, col
    assert set(df.status) <= set(ndsweep.STATUS_NAMES)
    meta = ndsweep.load(out).attrs["ndsweep"]
    assert meta["kind"] == "climb_map" and "T_ratio" in meta["study"]
    assert {"jax", "diffrax", "ndsweep"} <= set(meta["versions"])
    assert meta["solver"]["rtol"] == 1e-7
    # dimensional columns follow from the groups and the cart
    c = ndsweep.load_cart(ROOT / "studies" / "paper_cart.toml")
    np.testing.assert_allclose(df.step_height_m, df.h_r * c.wheel_radius, rtol=1e-12)
    np.testing.assert_allclose(df.t_top_s, df.t_top * c.units.time, rtol=1e-12)


def test_static_study_is_the_closed_form(tmp_path):
    out = tmp_path / "fig2.parquet"
    df = run_study(load_study(ROOT / "studies" / "fig2.toml"), out, progress=False)
    s = np.sqrt(df.h_r * (2 - df.h_r))
    expected = s / df.b_r * (1 - 0.5) / (1 + s / df.b_r)
    np.testing.assert_allclose(df.static_torque_mgb, expected, rtol=1e-12)
    # Fig. 2's trends: up with h/r, down with b/r
    for _, g in df.groupby("b_r"):
        assert g.sort_values("h_r").static_torque_mgb.is_monotonic_increasing
    for _, g in df.groupby("h_r"):
        assert g.sort_values("b_r").static_torque_mgb.is_monotonic_decreasing


def test_fig7_picture_draws_one_curve_per_K(tmp_path, fig7_small):
    df, _, result = fig7_small
    meta = ndsweep.read_metadata(result)
    fig = ndsweep.plot_result(df, meta, tmp_path / "fig7.png")
    (ax,) = fig.axes
    assert ax.get_xlabel() == "$h/r$" and ax.get_ylabel() == "$T_{min}/(mgb)$"
    curves = data_lines(ax, marker="o")
    assert len(curves) == df.K.nunique()
    for line, (_, g) in zip(curves, df.groupby("K", sort=True), strict=True):
        g = g.sort_values("h_r")
        np.testing.assert_array_equal(line.get_ydata(), g.min_torque_mgb)
    # the dashed static curve is the closed form (c_x/b from the cart)
    (static,) = [ln for ln in data_lines(ax) if ln.get_linestyle() == "--"]
    h = np.asarray(static.get_xdata())
    rs = np.sqrt(h * (2 - h)) / df.b_r.iloc[0]
    expected = rs * (1 - df.cx_b.iloc[0]) / (1 + rs)
    np.testing.assert_allclose(static.get_ydata(), expected, rtol=1e-12)
    assert_png(tmp_path / "fig7.png", fig.get_size_inches())


def test_cli_run_and_plot(tmp_path, capsys, fig7_small):
    _, _, result = fig7_small
    png = tmp_path / "fig7.png"
    assert main(["plot", str(result), "--out", str(png)]) == 0
    assert_png(png, (7.5, 5))
    out = tmp_path / "s.parquet"
    assert (
        main(
            [
                "run",
                str(ROOT / "studies" / "fig2.toml"),
                "--out",
                str(out),
                "--no-progress",
                "--plot",
                str(tmp_path / "s.png"),
            ]
        )
        == 0
    )
    assert_png(tmp_path / "s.png", (7.5, 5))
    capsys.readouterr()


GOOD = """kind = "min_torque"
[base]
cart = "{cart}"
step_height = 0.016
[grid]
K = [100, 200]
"""


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda t: t.replace("K = [100, 200]", "Kappa = [1, 2]"), "unknown grid axis 'Kappa'"),
        (lambda t: t.replace("K = [100, 200]", "K = []"), "empty"),
        (lambda t: t.replace("K = [100, 200]", "K = {linspace = [1, 2, 0]}"), "empty"),
        (
            lambda t: t.replace("K = [100, 200]", "h_r = [0.5, 1.2]"),
            "group 'h_r' = 1.2: expected a number in (0, 1)",
        ),
        (lambda t: t.replace('kind = "min_torque"', 'kind = "maximum"'), "'kind'"),
        (lambda t: "colour = 3\n" + t, "unknown key 'colour'"),
        (lambda t: t + "[solver]\nrtoll = 1e-6\n", "unknown key 'rtoll'"),
        (lambda t: t.replace("K = [100, 200]", "K = [100, 'x']"), "not a finite number"),
        (lambda t: t + "[input]\ntype = 'ramp'\n", "ramp_rate"),
        (lambda t: t.replace("K = [100, 200]", "T_mgb = [0.03]"), "climb_map"),
        (
            lambda t: t.replace("K = [100, 200]", "Jw_mb2 = [0.0, -1e-4]"),
            "group 'Jw_mb2' = -0.0001: expected a number >= 0",
        ),
        (lambda t: "kind = [", "not valid TOML"),
    ],
)
def test_bad_study_one_line_exit_2(tmp_path, capsys, edit, needle):
    f = tmp_path / "bad.toml"
    f.write_text(edit(GOOD.format(cart=ROOT / "studies" / "paper_cart.toml")))
    code = main(["run", str(f), "--out", str(tmp_path / "x.parquet"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and one_line_error(err) and needle in err, err


def test_not_an_ndsweep_result(tmp_path, capsys):
    f = tmp_path / "other.parquet"
    pd.DataFrame({"a": [1, 2]}).to_parquet(f)
    assert main(["plot", str(f)]) == 2
    assert "not an ndsweep result" in capsys.readouterr().err
    g = tmp_path / "junk.parquet"
    g.write_text("hello")
    assert main(["plot", str(g)]) == 2
    assert "not a Parquet file" in capsys.readouterr().err


def test_failed_points_are_rows(tmp_path):
    """A point without a rest state (the preload alone climbs the soft tire) is a row with
    its status, and the sweep goes on."""
    f = tmp_path / "s.toml"
    f.write_text(
        GOOD.format(cart=ROOT / "studies" / "paper_cart.toml")
        .replace("step_height = 0.016", "step_height = 0.003")
        .replace("K = [100, 200]", "K = [40, 146]")
        + "[run]\nchunk_size = 2\n"
    )
    df = run_study(load_study(f), tmp_path / "s.parquet", progress=False)
    assert list(df.status) == ["no_equilibrium", "ok"]
    assert np.isnan(df.min_torque_mgb[0]) and np.isfinite(df.min_torque_mgb[1])
    # the metadata read back is the study's, and plain JSON
    meta = json.loads(json.dumps(ndsweep.load(tmp_path / "s.parquet").attrs["ndsweep"]))
    assert meta["kind"] == "min_torque" and meta["axes"] == {"K": [40.0, 146.0]}


def test_run_batch_gives_single_runs_numbers_in_small_batches_and_in_the_pool(
    cart, monkeypatch, tmp_path
):
    # A block of up to 16 runs design by design in simulate_jit's own program: its numbers,
    # bit for bit, each design's with its own groups, level and horizon. A larger one goes
    # through the lane pool (vectorised: the same runs to round-off), traced once for any
    # batch its block holds. The default block fits the batch (`fitted_block`).
    from ndsweep.engine.batch import fitted_block

    assert [fitted_block(n) for n in (1, 3, 4, 16, 17, 200, 256, 5000)] == [
        1, 4, 4, 16, 32, 256, 256, 256,
    ]  # fmt: skip
    n = 20
    designs = [
        ndsweep.to_groups(cart.replace(k_radial=cart.k_radial * (0.8 + 0.02 * i)), 0.016)
        for i in range(n)
    ]
    batch = stack(designs)
    levels = cart.units.to_nd(np.linspace(3.0, 6.0, n), "torque")
    horizons = (3.0 + 0.05 * np.arange(n)) / cart.units.time
    settings = ndsweep.SolverSettings()
    monkeypatch.setattr(stored, "store_dir", lambda: tmp_path)  # the pool's program traces
    stored.clear("run_batch", stored=False)
    before = TRACE_COUNT["run_batch"]
    pooled = ndsweep.run_batch(batch, levels, horizons, settings)  # block 32
    part = jax.tree.map(lambda x: x[:17], batch)
    again = ndsweep.run_batch(part, levels[:17], horizons[:17], settings)  # block 32 too
    assert TRACE_COUNT["run_batch"] - before == 1
    monkeypatch.undo()

    def first(k, **block):
        part = jax.tree.map(lambda x: x[:k], batch)
        return ndsweep.run_batch(part, levels[:k], horizons[:k], settings, **block)

    # a block of 4 (the default's), of 1 (a lone run), five with a block of 4 (design by
    # design all the same, nothing padded), and one of 16 (the largest run design by design)
    small = {"4": first(4), "1": first(1), "5 in blocks of 4": first(5, block=4), "16": first(16)}
    singles = [
        ndsweep.simulate_jit(d, ndsweep.step_input(lv), h, settings)
        for d, lv, h in zip(designs, levels, horizons, strict=True)
    ]
    # every field of every run, so that the stacked unpacking is checked leaf by leaf
    paths = [jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_leaves_with_path(pooled)]
    single_leaves = [jax.tree.leaves(r) for r in singles]
    small_leaves = {name: jax.tree.leaves(run) for name, run in small.items()}
    for i, field in enumerate(paths):
        single = np.array([np.asarray(leaves[i]) for leaves in single_leaves])
        for name, leaves in small_leaves.items():
            got = np.asarray(leaves[i])
            np.testing.assert_array_equal(got, single[: len(got)], err_msg=f"{name}: {field}")
    for field in ("climbed", "status", "steps", "t_top", "t_end", "max_compression", "min_F_N"):
        # the pool's program does not depend on the rest of its block
        np.testing.assert_array_equal(getattr(again, field), getattr(pooled, field)[:17])
    top = np.array([float(r.t_top) for r in singles])
    np.testing.assert_array_equal(pooled.climbed, [bool(r.climbed) for r in singles])
    assert pooled.climbed.any() and not pooled.climbed.all()
    np.testing.assert_allclose(pooled.t_top, top, rtol=1e-6)
