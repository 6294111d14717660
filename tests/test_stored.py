"""Stored executables (`ndsweep.engine.stored`, `ndsweep.engine.executables`): a second
process loads what the first traced, and runs each device's executable read from its file,
whether it was compiled or read from the compilation cache, with the same numbers; a
damaged file is replaced; the key follows everything a program depends on; without a
cache nothing is stored; and the command line answers --version without importing JAX."""

import dataclasses
import json
import os
import pickle
import subprocess
import sys
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ndsweep
from ndsweep.engine import executables, stored
from ndsweep.engine.jitted import _STORED

from .helpers import PAPER_CART, ROOT

# One design's minimum torque in a fresh process; says whether the integrator was imported
# (it is imported only to trace).
_SCRIPT = f"""
import json, sys, warnings
import jax
import ndsweep
from ndsweep.engine import executables
hits = []  # the compilation cache's answers
jax.monitoring.register_event_listener(
    lambda event, **_: hits.append(event) if event.endswith("cache_hits") else None
)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    p = ndsweep.to_groups(ndsweep.load_cart({str(PAPER_CART)!r}), 0.016)
    th = ndsweep.min_climb_torque_jit(p, ndsweep.SolverSettings(rtol=1e-6, atol=1e-8))
print(json.dumps(dict(
    torque=float(th.torque).hex(),
    t_top=float(th.run.t_top).hex(),
    steps=int(th.run.steps),
    traced="diffrax" in sys.modules,
    read=executables.READ[0],
    hits=len(hits),
    warnings=[str(w.message) for w in caught],
)))
"""


def _run(cache, script=_SCRIPT, **env):
    out = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
        env={**os.environ, "NDSWEEP_CACHE_DIR": str(cache), **env},
    )
    return json.loads(out.stdout)


def _files(cache, suffix=".exported"):
    folder = cache / "ndsweep-exported"
    return sorted(f.name for f in folder.glob(f"*{suffix}")) if folder.is_dir() else []


def test_a_second_process_loads_what_the_first_traced(tmp_path):
    cache = tmp_path / "cache"
    plain = _run(cache, NDSWEEP_NO_CACHE="1")  # no cache: traced, nothing stored
    assert plain["traced"] and _files(cache) == []
    first = _run(cache)
    assert first["traced"]
    files = _files(cache)
    assert len(files) == 1 and files[0].startswith("min_climb_torque-")
    # the first stored its executable (compiled fresh); the second runs it as read
    (executable,) = _files(cache, executables.SUFFIX)
    assert executable.startswith(files[0].removesuffix(".exported"))
    second = _run(cache)
    assert not second["traced"] and not second["warnings"]  # loaded, not traced
    assert second["read"] == 1
    assert _files(cache) == files
    # Without its executable's file the module is compiled again, the compilation cache
    # answering; that executable cannot be serialised again (XLA's CPU client loses its
    # kernels), so it is stored as the bytes the cache read, and a fresh process runs it.
    (cache / "ndsweep-exported" / executable).unlink()
    from_cache = _run(cache)
    assert from_cache["read"] == 0 and from_cache["hits"] >= 1
    assert _files(cache, executables.SUFFIX) == [executable]
    again = _run(cache)
    assert again["read"] == 1 and not again["warnings"]
    # the same numbers, to the last bit, whichever way the program came
    for r in (first, second, from_cache, again):
        assert (r["torque"], r["t_top"], r["steps"]) == (
            plain["torque"],
            plain["t_top"],
            plain["steps"],
        )
    assert float.fromhex(first["torque"]) > 0

    # a damaged executable: a warning, deleted, compiled again, the same numbers (the
    # process that refused it stores no executables: the next one does)
    stored_executable = cache / "ndsweep-exported" / executable
    stored_executable.write_bytes(stored_executable.read_bytes()[:1000])
    damaged = _run(cache)
    assert damaged["read"] == 0 and not damaged["traced"]
    assert any("unreadable" in w and executable in w for w in damaged["warnings"])
    assert damaged["torque"] == plain["torque"] and not stored_executable.exists()

    # a damaged module: a warning, traced again, rewritten, the same numbers
    path = cache / "ndsweep-exported" / files[0]
    path.write_bytes(path.read_bytes()[:1000])
    third = _run(cache)
    assert third["traced"]
    assert any("unreadable" in w and files[0] in w for w in third["warnings"])
    assert third["torque"] == plain["torque"] and path.stat().st_size > 1000
    assert stored_executable.stat().st_size > 1000  # stored again


def _key_file(**change):
    """The stored file of `min_climb_torque_jit`'s program for the paper cart, with the
    call changed by `change` (settings, shapes)."""
    p = ndsweep.to_groups(ndsweep.load_cart(PAPER_CART), 0.016)
    settings = change.get("settings", ndsweep.SolverSettings())
    thresholds = ndsweep.ThresholdSettings().search()
    if "shape" in change:
        p = jax.tree.map(lambda x: jnp.full(change["shape"], x), p)
    horizon = jnp.full(jnp.shape(p.h_r), 13.6)
    return _STORED["min_climb_torque"].path_for(
        p, horizon, settings=settings, thresholds=thresholds
    )


def test_the_key_follows_what_a_program_depends_on(monkeypatch):
    base = _key_file()
    assert base is not None and base.parent == stored.store_dir()
    assert _key_file() == base  # deterministic
    # the tolerances and the step cap are the program's data: one program serves them all
    tolerances = ndsweep.SolverSettings(rtol=1e-6, atol=1e-8, dtmax_fraction=0.05)
    assert _key_file(settings=tolerances) == base
    assert _key_file(settings=dataclasses.replace(ndsweep.SolverSettings(), max_steps=7)) != base
    assert _key_file(settings=ndsweep.SolverSettings(energy_stop=False)) != base
    assert _key_file(shape=(3,)) != base
    # an edited ndsweep, or other versions, never load programs traced from other code
    monkeypatch.setattr(stored, "_source", ["edited"])
    assert _key_file() != base
    monkeypatch.undo()
    monkeypatch.setattr(stored, "versions", lambda: {"jax": "0.0.1"})
    assert _key_file() != base


def test_without_a_cache_nothing_is_stored(monkeypatch):
    monkeypatch.setattr(stored, "store_dir", lambda: None)
    assert _key_file() is None


def test_the_command_line_answers_without_jax():
    code = (
        "import sys\n"
        "from ndsweep.cli import main\n"
        "for argv in (['--version'], ['--help'], ['run', '--help']):\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit:\n"
        "        pass\n"
        "print('jax' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=False
    )
    assert out.stdout.strip().splitlines()[-1] == "False", out.stdout + out.stderr


def _tiny(monkeypatch, tmp_path):
    """A small StoredJit with its store in tmp_path (cheap to trace and compile)."""
    monkeypatch.setattr(stored, "store_dir", lambda: tmp_path)
    stored.clear("tiny_test", stored=False)
    return stored.StoredJit("tiny_test", lambda x, power: {"y": x**power, "n": x.size})


def test_a_stored_program_round_trips_with_its_result_structure(monkeypatch, tmp_path):
    f = _tiny(monkeypatch, tmp_path)
    x = jnp.arange(4.0)
    first = f(x, power=3)
    assert sorted(p.name for p in tmp_path.iterdir())[0].startswith("tiny_test-")
    stored.clear("tiny_test", stored=False)  # forget it in this process: load it back
    again = f(x, power=3)
    assert set(again) == {"y", "n"}
    assert jnp.array_equal(again["y"], x**3) and int(again["n"]) == 4
    assert jnp.array_equal(first["y"], again["y"])
    assert f.path_for(x, power=2) != f.path_for(x, power=3)


def _awkward(x):
    """Results of every dtype a program may give, with the values that a conversion
    through float64 (or the CPU's flush of subnormals to zero) would change or lose: NaN
    payloads, -0.0, subnormals, int64 and uint64 beyond 2**53, narrow integers and floats
    at their extremes, booleans."""
    bits = jnp.array([0x7FF8000000000001, 0x7FF0000000000123, 1, -(2**63)], dtype=jnp.int64)
    on = x[0] > 0  # (a selected constant: no arithmetic touches the subnormals)
    f32 = jnp.array([3.4028235e38, 1e-45, -0.0, jnp.nan], dtype=jnp.float32)
    f16 = jnp.array([65504.0, 6e-8, -0.0], dtype=jnp.float16)
    return {
        "f64": jnp.concatenate([jax.lax.bitcast_convert_type(bits, jnp.float64), -0.0 * x]),
        "i64": jnp.array([2**62 + 1, -(2**53) - 1], dtype=jnp.int64) + x[:2].astype(jnp.int64),
        "u64": jnp.array([2**64 - 1, 2**53 + 1], dtype=jnp.uint64),
        "i32": jnp.array([-(2**31), 2**31 - 1], dtype=jnp.int32),
        "u32": jnp.array([2**32 - 1, 7], dtype=jnp.uint32),
        "i8": jnp.array([-128, 127], dtype=jnp.int8),
        "f32": jnp.where(on, f32, jnp.float32(1.0)),
        "f16": jnp.where(on, f16, jnp.float16(1.0)),
        "flag": x > 1.5,
    }


def _bits(tree):
    return {k: np.asarray(v).view(np.uint8).tobytes() for k, v in tree.items()}


def test_a_programs_results_come_back_bit_for_bit(monkeypatch, tmp_path):
    # A stored program gives its results as one int64 array of their bits (`Packing.
    # words`); every dtype must come back with the plain jit's bits and dtype, on a host
    # call, in a caller's trace, from `each` and from `each_entry` (one entry per device,
    # with one device and with two)
    monkeypatch.setattr(stored, "store_dir", lambda: tmp_path)
    stored.clear("awkward_test", stored=False)
    f = stored.StoredJit("awkward_test", _awkward)
    x = np.array([1.0, 2.0, 3.0])
    plain = jax.jit(_awkward)(x)
    assert np.asarray(plain["f32"])[1] != 0  # (the subnormal is there to be kept)
    want = _bits(plain)
    assert _bits(f(x)) == want
    assert {k: v.dtype for k, v in f(x).items()} == {k: v.dtype for k, v in plain.items()}
    assert _bits(jax.jit(lambda x: f(x))(jnp.asarray(x))) == want
    stored.clear("awkward_test", stored=False)  # loaded from its file
    assert _bits(f(x)) == want
    devices = jax.devices()[:2]
    ys = [x, x + 1.0][: len(devices)]
    for out, y in zip(f.each([(y,) for y in ys], devices)(), ys, strict=True):
        assert _bits(out) == _bits(jax.jit(_awkward)(y))
    for k in {1, len(devices)}:
        stacked = f.each_entry((np.stack(ys[:k]),), devices[:k])()
        for i, y in enumerate(ys[:k]):
            assert _bits({key: v[i] for key, v in stacked.items()}) == _bits(jax.jit(_awkward)(y))
        assert all(v.flags.writeable for v in stacked.values())  # the caller's arrays


def test_a_host_call_uses_the_executable_of_a_block(monkeypatch, tmp_path):
    # A call on host values runs the device's executable that `each` and `each_entry`
    # compiled (`_Loaded.dispatch_on`): nothing is compiled again, nor run through the
    # jitted module (which would read the executable from the compilation cache a second
    # time, 0.3 s for a run's program)
    f = _tiny(monkeypatch, tmp_path)
    x = np.arange(4.0)
    f(jnp.asarray(x), power=3)  # traced and stored
    stored.clear("tiny_test", stored=False)  # loaded from its file
    device = jax.devices()[0]
    f.each_entry((x[None],), [device], power=3)()
    (program,) = [v for k, v in stored._loaded.items() if k[0] == "tiny_test"]
    assert set(program.compiled) == {device.id}

    def refuse(*args, **kwargs):
        raise AssertionError("compiled or dispatched through the jit again")

    monkeypatch.setattr(stored._Loaded, "_compile", refuse)
    monkeypatch.setattr(stored._Loaded, "dispatch", refuse)
    assert np.array_equal(f(x, power=3)["y"], x**3)


def test_settings_split_keeps_every_value_exactly():
    # The data fields' split (`_split`) is cached per settings value: a settings value
    # that cannot be hashed (an array field) is split uncached, and 0.0 and -0.0, equal
    # as numbers, keep their own bits
    a = stored._split({"s": _Scaled(0.0, 2)})[1]["s"]
    b = stored._split({"s": _Scaled(-0.0, 2)})[1]["s"]
    assert a.tobytes() != b.tobytes() and a.tobytes() == np.array([0.0]).tobytes()
    key, data = stored._split({"s": _Scaled(np.array(2.5), 2)})
    assert key["s"] == _Scaled(None, 2) and data["s"].tolist() == [2.5]


def test_packing_rows_are_each_calls_packing():
    # `Packing.pack_rows` packs several calls at once: its row i must be `pack` of call i,
    # for scalars and arrays of several dtypes interleaved
    avals = [((), "<f8"), ((3,), "<f8"), ((), "<i4"), ((2, 2), "<f8"), ((), "<f8"), ((), "|b1")]
    packing = stored.Packing(avals)
    rng = np.random.default_rng(0)
    n = 5
    batched = [(rng.normal(size=(n, *shape)) * 100).astype(dtype) for shape, dtype in avals]
    rows = packing.pack_rows(batched)
    for i in range(n):
        alone = packing.pack([x[i] for x in batched])
        assert [r[i].tobytes() for r in rows] == [a.tobytes() for a in alone]
        assert [r.dtype for r in rows] == [a.dtype for a in alone]


@dataclasses.dataclass(frozen=True)
class _Scaled:
    scale: float
    power: int
    data_fields = ("scale",)


def test_settings_data_fields_are_the_programs_data(monkeypatch, tmp_path):
    # A settings field named in `data_fields` goes into the program as data: every value
    # shares one trace and one stored file, and each call computes with its own value
    # (a program that kept the first value as a constant would fail the second check).
    monkeypatch.setattr(stored, "store_dir", lambda: tmp_path)
    stored.clear("scaled_test", stored=False)
    f = stored.StoredJit("scaled_test", lambda x, s: x**s.power * s.scale)
    x = jnp.arange(4.0)
    before = stored.TRACE_COUNT["scaled_test"]
    for scale in (2.0, 0.5, 3.0):
        assert jnp.array_equal(f(x, s=_Scaled(scale, 2)), x**2 * scale)
    assert stored.TRACE_COUNT["scaled_test"] - before == 1
    assert f.path_for(x, s=_Scaled(2.0, 2)) == f.path_for(x, s=_Scaled(5.0, 2))
    assert f.path_for(x, s=_Scaled(2.0, 2)) != f.path_for(x, s=_Scaled(2.0, 3))
    stored.clear("scaled_test", stored=False)  # loaded back from its file: the same
    assert jnp.array_equal(f(x, s=_Scaled(7.0, 2)), x**2 * 7.0)
    assert stored.TRACE_COUNT["scaled_test"] - before == 1


def test_a_program_called_in_a_callers_own_trace_gives_traced_results(monkeypatch, tmp_path):
    # Arguments traced by the caller's own jit are packed in the trace and the results
    # given back traced (packing host values with numpy would fail on them); traced first
    # there, and once stored. (A stored module has no batching rule: `jax.vmap` batches
    # the plain functions, `ndsweep.simulate` and the others, not the jitted entry points.)
    f = _tiny(monkeypatch, tmp_path)
    x = jnp.arange(4.0)
    for _ in range(2):
        traced = jax.jit(lambda x: f(x, power=3)["y"])(x)
        assert jnp.array_equal(traced, x**3)
        assert jnp.array_equal(f(x, power=3)["y"], x**3)


def test_the_tolerances_as_data_give_the_numbers_of_constants(cart):
    # The solver's tolerances and step cap go into a stored program as data; the integrator
    # jitted with them as constants must give the same run, bit for bit, at settings other
    # than the defaults (and other than the first settings that program was called with)
    from ndsweep.engine.integrate import simulate

    p = ndsweep.to_groups(cart, 0.016)
    level = cart.units.to_nd(4.2, "torque")
    ndsweep.simulate_jit(p, ndsweep.step_input(level), 13.6)  # the program, at the defaults
    settings = ndsweep.SolverSettings(rtol=1e-6, atol=1e-8, dtmax_fraction=0.05)
    as_data = ndsweep.simulate_jit(p, ndsweep.step_input(level), 13.6, settings)
    constants = jax.jit(simulate, static_argnames="settings")(
        p, ndsweep.step_input(level), 13.6, settings=settings
    )
    default = ndsweep.simulate_jit(p, ndsweep.step_input(level), 13.6)
    assert int(as_data.steps) != int(default.steps)  # the settings do change the run
    for name in ("climbed", "status", "steps", "t_top", "t_end", "max_compression", "min_F_N"):
        assert np.array_equal(getattr(as_data, name), getattr(constants, name)), name


def test_a_loaded_program_runs_on_every_device_of_a_block(monkeypatch, tmp_path):
    # A block split over two devices compiles the loaded program for both (`_Loaded.
    # load_on`: side by side, except that a program just stored here compiles for one
    # device first); each share must come back computed, on its own device, by the
    # executable compiled for that device, and no device compiled twice.
    devices = jax.devices()[:2]
    if len(devices) < 2:
        pytest.skip("needs two devices")
    f = _tiny(monkeypatch, tmp_path)
    f(jnp.arange(4.0), power=3)  # traced and stored
    shares = [(jnp.arange(4.0),), (jnp.arange(4.0) + 10.0,)]
    for fresh in (True, False):  # as just stored, then loaded from its file
        if not fresh:
            stored.clear("tiny_test", stored=False)
        compiled = []
        monkeypatch.setattr(stored._Loaded, "_compile", _counting(compiled))
        dispatched = []
        monkeypatch.setattr(stored._Loaded, "dispatch_on", _recording(dispatched))
        for _ in range(2):  # the second call compiles nothing
            outs = f.each(shares, devices, power=3)()
        assert len(dispatched) == 2 * len(shares)
        for (x,), out, (packed, device) in zip(shares, outs, dispatched, strict=False):
            assert all(flat.devices() == {device} for flat in packed)
            assert jnp.array_equal(out["y"], x**3)
        (program,) = [v for k, v in stored._loaded.items() if k[0] == "tiny_test"]
        assert isinstance(program, stored._Loaded)
        assert set(program.compiled) == {d.id for d in devices}
        for device in devices:  # each device's executable is its own
            assert program.compiled[device.id].input_shardings[0][0].device_set == {device}
        # just stored: device 0 first (it writes the compilation cache's entry), then
        # device 1; loaded from the file: both side by side
        assert (compiled if fresh else sorted(compiled)) == [0, 1]
        monkeypatch.undo()
        f = _tiny(monkeypatch, tmp_path)


def _recording(dispatched):
    real = stored._Loaded.dispatch_on

    def dispatch_and_record(self, flats, device):
        out = real(self, flats, device)
        dispatched.append((out, device))
        return out

    return dispatch_and_record


def _counting(compiled):
    real = stored._Loaded._compile

    def compile_and_count(self, device):
        compiled.append(device.id)
        real(self, device)

    return compile_and_count


def test_a_cache_that_cannot_be_written_warns_and_runs_on(monkeypatch, tmp_path):
    f = _tiny(monkeypatch, tmp_path)

    def refuse(path, write):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(stored, "atomic_write_bytes", refuse)
    with pytest.warns(ndsweep.NdsweepWarning, match="cannot store the executable"):
        out = f(jnp.arange(3.0), power=2)
    assert jnp.array_equal(out["y"], jnp.arange(3.0) ** 2)
    assert [f for f in tmp_path.iterdir() if f.suffix != ".lock"] == []


# A process that prepares a small stored program; with HOLD, its first compile waits 3 s
# (under the program's lock, if there is one), and it says when it holds and releases it.
_LOCKING = """
import json, os, sys, time
import jax.numpy as jnp
import ndsweep
from ndsweep.engine import executables, stored
if os.environ.get("HOLD"):
    dispatch = stored._Loaded.dispatch
    def slow(self, flats):
        first = self.lock is not None
        if first:
            print("holding", flush=True)
            time.sleep(3.0)
        out = dispatch(self, flats)
        if first:
            print("released", time.time(), flush=True)
            time.sleep(3.0)  # alive, the lock released: the other must not wait for this
            print("exits", time.time(), flush=True)
        return out
    stored._Loaded.dispatch = slow
else:
    folder = stored.store_dir()
    while not list(folder.glob("tiny_test-*.exported")):
        time.sleep(0.05)
f = stored.StoredJit("tiny_test", lambda x, power: {"y": x**power})
y = f(jnp.arange(4.0), power=3)["y"]
print("done", time.time(), stored.TRACE_COUNT["tiny_test"], y.tolist(), flush=True)
"""


def test_a_second_process_waits_for_the_first_compile_instead_of_its_own(tmp_path):
    # Two processes starting on one cold store: the second waits for the first's compile
    # (the stored program's lock) and then loads its module, untraced; without the lock it
    # would load the module at once and compile the same program beside the first.
    env = {**os.environ, "NDSWEEP_CACHE_DIR": str(tmp_path)}
    first = subprocess.Popen(
        [sys.executable, "-c", _LOCKING],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env={**env, "HOLD": "1"},
    )
    assert first.stdout is not None and first.stdout.readline().strip() == "holding"
    second = subprocess.run(
        [sys.executable, "-c", _LOCKING],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=120,
    )
    lines = first.communicate(timeout=120)[0].split()
    assert first.returncode == 0 and second.returncode == 0, second.stderr
    released = float(lines[lines.index("released") + 1])
    exits = float(lines[lines.index("exits") + 1])
    done, when, traces, y = second.stdout.split(maxsplit=3)
    # it waited for the compile, not for the first process to end
    assert done == "done" and released <= float(when) < exits
    assert int(traces) == 0 and json.loads(y) == [0.0, 1.0, 8.0, 27.0]


def test_a_users_own_input_type_is_never_stored():
    import equinox as eqx

    class MyInput(eqx.Module):  # its code is not in ndsweep's source hash
        level: jax.Array

        def __call__(self, t):
            return self.level

    p = ndsweep.to_groups(ndsweep.load_cart(PAPER_CART), 0.016)
    f = _STORED["simulate"]
    ours = f.path_for(
        p, ndsweep.step_input(0.05), jnp.asarray(13.6), settings=ndsweep.SolverSettings()
    )
    assert ours is not None
    theirs = f.path_for(
        p, MyInput(jnp.asarray(0.05)), jnp.asarray(13.6), settings=ndsweep.SolverSettings()
    )
    assert theirs is None


def test_debugging_checks_are_never_stored(monkeypatch):
    # equinox's checks as host callbacks cannot be exported: such programs are traced
    assert stored.store_dir() is not None
    monkeypatch.setenv("EQX_ON_ERROR", "raise")
    assert stored.store_dir() is None


_SERIES = f"""
import json, sys
import jax
import ndsweep
events = []  # the compilation cache's: a request at each compile, a hit where it read one
jax.monitoring.register_event_listener(
    lambda event, **_: events.append(event) if "compilation_cache" in event else None
)
missed = []  # the compile time of each request the cache did not answer
def on_compile(event, duration, **_):
    if event == "/jax/core/compile/backend_compile_duration":
        asked = events.count("/jax/compilation_cache/compile_requests_use_cache")
        if asked > events.count("/jax/compilation_cache/cache_hits") + len(missed):
            missed.append(duration)
jax.monitoring.register_event_duration_secs_listener(on_compile)
from ndsweep.engine import executables
cart = ndsweep.load_cart({str(PAPER_CART)!r})
p = ndsweep.to_groups(cart, 0.016)
df, run = ndsweep.trajectory(
    p, ndsweep.step_input(4.5 / cart.units.torque), cart.units.to_nd(3.0, "time")
)
print(json.dumps(dict(
    t_top=float(run.t_top).hex(),
    rows=len(df),
    c=[float(x).hex() for x in df.c],
    traced="diffrax" in sys.modules,
    requests=events.count("/jax/compilation_cache/compile_requests_use_cache"),
    hits=events.count("/jax/compilation_cache/cache_hits"),
    missed=missed,
    read=executables.READ[0],
)))
"""


def test_a_warm_time_series_does_not_import_the_integrator():
    """A time series' stored programs carry the run's state between segments; loading them
    unpickles its type, whose module used to be the integrator's (diffrax and all, 0.5
    to 0.7 s of every warm `ndsweep simulate`). Run twice against the suite's cache: the
    second process loads what the first stored (or found), imports no diffrax, and gives
    the same series to the last bit."""
    runs = [_run(ROOT / ".jax_cache", _SERIES) for _ in range(2)]
    first, second = runs
    assert not second["traced"]
    # nor compiles anything that costs: its programs' executables are read from their
    # files (`ndsweep.engine.executables`), and any compile it still asks for is read from
    # the compilation cache, except a program whose compile takes about the cache's
    # threshold (`MIN_CACHED_COMPILE_S`, 0.05 s; such a program is not kept, and at 0.04 s
    # was not in one run). The small programs were once compiled every time (about 0.3 s
    # each, under a threshold of 0.5 s that was once set): a miss of 0.2 s or more fails.
    from ndsweep.config import MIN_CACHED_COMPILE_S

    assert second["read"] > 0
    assert second["hits"] + len(second["missed"]) == second["requests"]
    assert all(s < 4 * MIN_CACHED_COMPILE_S for s in second["missed"]), second["missed"]
    assert second["rows"] > 10 and float.fromhex(second["t_top"]) > 0  # it climbed
    assert (second["t_top"], second["c"]) == (first["t_top"], first["c"])


def test_an_executable_for_another_device_or_module_is_not_run(monkeypatch, tmp_path):
    # A stored executable must be of its module and take its arguments on its device: a
    # file that is not (another device's, another module's) is refused with a warning and
    # deleted, the program compiled, with the right results; the process that refused it
    # stores no more executables, and the next one stores it again.
    devices = jax.devices()[:2]
    if len(devices) < 2:
        pytest.skip("needs two devices")
    f = _tiny(monkeypatch, tmp_path)
    shares = [(jnp.arange(4.0),), (jnp.arange(4.0) + 10.0,)]

    def in_a_new_process():
        stored.clear("tiny_test", stored=False)
        monkeypatch.setattr(executables, "_failed", False)
        outs = f.each(shares, devices, power=3)()
        for (x,), out in zip(shares, outs, strict=True):
            assert jnp.array_equal(out["y"], x**3)

    in_a_new_process()  # traced and stored, with both executables
    files = sorted(tmp_path.glob(f"tiny_test-*{executables.SUFFIX}"))
    assert [p.name[-7:] for p in files] == ["-d0.xla", "-d1.xla"]
    for case in ("device", "module"):
        if case == "device":  # device 0's executable as device 1's
            files[1].write_bytes(files[0].read_bytes())
        else:  # device 1's, of another module
            item = pickle.loads(zlib.decompress(files[1].read_bytes()))
            item["module"] = "another module"
            files[1].write_bytes(zlib.compress(pickle.dumps(item)))
        with pytest.warns(ndsweep.NdsweepWarning, match="unreadable"):
            in_a_new_process()
        assert not files[1].exists() and executables._failed
        in_a_new_process()
        assert files[1].exists()


def test_an_executable_is_kept_apart_by_the_machine_it_was_compiled_on(monkeypatch):
    # XLA compiles for this machine's processor and under its XLA flags: another machine
    # sharing the cache folder, or other flags, must not read this one's executables.
    module = stored.store_dir() or ROOT
    device = jax.devices()[0]
    here = executables.path_for(module / "p-0.exported", device)
    for change in ("XLA_FLAGS", "processor"):
        monkeypatch.setattr(executables, "_machine", [])
        if change == "XLA_FLAGS":
            monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", "") + " --xla_other=1")
        else:
            import platform

            monkeypatch.setattr(platform, "processor", lambda: "another processor")
        assert executables.path_for(module / "p-0.exported", device) != here
        monkeypatch.undo()
    monkeypatch.setattr(executables, "_machine", [])
    assert executables.path_for(module / "p-0.exported", device) == here
    other = executables.path_for(module / "p-0.exported", jax.devices()[-1])
    assert (other == here) == (len(jax.devices()) == 1)
