"""Sizes refused before any work (jaxsusp.limits at every entry point), divergence flagged by
simulate, and the command line's refusals: negative numbers reach the option's check, --out is
checked before anything runs, --allow-long and --repair reach the library."""

from __future__ import annotations

import contextlib
import importlib
import io as _io
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import limits, road
from jaxsusp.cli import main
from jaxsusp.controllers import Controller, param
from jaxsusp.reproduce import ReproduceConfig, reproduce

KEY = jax.random.PRNGKey(0)
CAR = js.VehicleParams.paper()
PASSIVE = js.controllers.passive()
SIMULATE = importlib.import_module("jaxsusp.simulate")   # the module (js.simulate is the function)


class Reached(Exception):
    """Raised by a stand-in for the compiled program: the call got past every check."""


def _never(*args, **kwargs):
    raise Reached


# ----------------------------------------------------------------------------------- roads


@pytest.mark.parametrize("kwargs, name, stream", [
    # 1e12 samples: the memory, before any allocation (a stream holds no samples: simulate_metrics
    # refuses its length)
    (dict(duration=1e9), "duration", False),
    (dict(duration=1e305, dt=1e-5), "duration", True),  # more steps than a float counts
    (dict(duration=1.0005), "duration", True),         # not a whole number of steps (used to be rounded)
    (dict(speed=1e-300), "speed", True),
    (dict(speed=1e300), "speed", True),
    (dict(dt=1e-300), "dt", True),
    (dict(dt=1e-9), "dt", True),
])
def test_iso8608_refuses_sizes_before_allocating(kwargs, name, stream):
    args = dict(road_class="C", speed=20.0, duration=1.0, dt=1e-3)
    args.update(kwargs)
    with pytest.raises(limits.LimitError, match=rf"\b{name}\b"):
        road.iso8608(KEY, **args)
    if stream:
        with pytest.raises(limits.LimitError, match=rf"\b{name}\b"):
            road.iso8608_stream(jax.random.split(KEY, 2), **args)


def test_stream_refuses_a_speed_of_one_car_and_a_history_beyond_memory():
    keys = jax.random.split(KEY, 100)
    speeds = np.full(100, 20.0)
    speeds[7] = 200.0
    with pytest.raises(limits.LimitError, match=r"\bspeed\b"):
        road.iso8608_stream(keys, "C", speeds, 1.0, 1e-3)
    # the rear wheels' history spans wheelbase / (speed dt) = 3.1e7 samples per car
    with pytest.raises(limits.LimitError, match=r"\bspeed\b"):
        road.iso8608_stream(keys, "C", 0.1, 1.0, 1e-6)
    assert road.iso8608_stream(keys, "C", np.linspace(0.1, 100.0, 100), 1.0, 1e-3).n_steps == 1000


def test_events_refuse_a_step_below_the_limit_and_a_road_beyond_memory():
    with pytest.raises(limits.LimitError, match=r"\bdt\b"):
        road.bump(0.05, 2.0, 20.0, 1.0, 1e-9)
    with pytest.raises(limits.LimitError, match=r"\bduration\b"):
        road.bump(0.05, 2.0, 20.0, 1e9, 1e-3)
    with pytest.raises(limits.LimitError, match=r"\bduration\b"):
        road.time_grid(1e12, 1e-3)


def test_iso8608_under_vmap_with_traced_speeds_still_runs():
    q = jax.vmap(lambda v: road.iso8608(KEY, "C", v, 0.1, 1e-3))(jnp.array([10.0, 20.0]))
    assert q.shape == (2, 101, 4) and bool(jnp.all(jnp.isfinite(q)))


# -------------------------------------------------------------------------------- simulate


def test_simulate_refuses_a_trajectory_beyond_memory_before_compiling(monkeypatch):
    monkeypatch.setattr(SIMULATE, "_simulate_batch_last", _never)
    many = js.controllers.skyhook(jnp.full((10_000,), 3000.0))      # 1e4 cars x 1e5 samples
    with pytest.raises(limits.LimitError, match=r"\bq\b"):
        js.simulate(CAR, many, jnp.zeros((100_001, 4)), 1e-3)
    with pytest.raises(limits.LimitError, match=r"\bdt\b"):
        js.simulate(CAR, PASSIVE, jnp.zeros((11, 4)), 1e-9)
    with pytest.raises(Reached):                              # a small one gets through
        js.simulate(CAR, PASSIVE, jnp.zeros((11, 4)), 1e-3)


def test_the_work_limit_is_refused_unless_allow_long(monkeypatch):
    monkeypatch.setattr(limits, "MAX_CAR_STEPS", 100)
    monkeypatch.setattr(SIMULATE, "_simulate_batch_last", _never)
    monkeypatch.setattr(SIMULATE, "_metrics_batch_last", _never)
    q = jnp.zeros((2, 101, 4))                                # 2 cars x 100 steps
    for run in (js.simulate, js.simulate_metrics):
        with pytest.raises(limits.LimitError, match=r"\bq\b"):
            run(CAR, PASSIVE, q, 1e-3)
        with pytest.raises(Reached):
            run(CAR, PASSIVE, q, 1e-3, allow_long=True)


def test_simulate_metrics_refuses_a_long_stream_before_compiling(monkeypatch):
    monkeypatch.setattr(SIMULATE, "_metrics_batch_last", _never)
    keys = jax.random.split(KEY, 1000)
    long = road.iso8608_stream(keys, "C", 20.0, 1e6, 1e-3)      # 1e12 car-steps
    with pytest.raises(limits.LimitError, match=r"\bq\b"):
        js.simulate_metrics(CAR, PASSIVE, long, 1e-3)
    # the XLA engine draws the stream one chunk at a time: by default the whole run is one chunk
    with pytest.raises(limits.LimitError, match=r"\bchunk_steps\b"):
        js.simulate_metrics(CAR, PASSIVE, long, 1e-3, engine="xla", allow_long=True)
    with pytest.raises(Reached):
        js.simulate_metrics(CAR, PASSIVE, long, 1e-3, engine="xla", allow_long=True, chunk_steps=1000)


class NanAfter(Controller):
    """A controller that commands NaN from time ``after`` [s] on (one value per car)."""

    after: jax.Array = param(shape=())
    name = "nan-after"

    def update(self, state, obs):
        return jnp.where(obs.t >= self.after, jnp.nan, 0.0) * jnp.ones(obs.q.shape), state


@pytest.mark.slow
def test_simulate_flags_and_warns_about_a_diverged_car():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tr = js.simulate(CAR, NanAfter(jnp.array([1.0, 0.05])), jnp.zeros((101, 4)), 1e-3)
    np.testing.assert_array_equal(tr.diverged, [False, True])
    # the force of step 50 (t = 0.05 s) is NaN, so the state after it, sample 51, is the first bad one
    np.testing.assert_array_equal(tr.diverged_step, [-1, 51])
    assert bool(jnp.all(jnp.isfinite(tr.x[0]))) and not bool(jnp.all(jnp.isfinite(tr.x[1, 51])))
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1 and "51" in messages[0]
    assert caught[0].filename == __file__                     # the warning points at the caller
    # the same criterion as the metrics of that trajectory
    assert np.asarray(js.metrics.summary(tr, CAR, weighted=False)["diverged_step"]).tolist() == [-1, 51]


# ---------------------------------------------------------------------------- command line


def _run(argv):
    out, err = _io.StringIO(), _io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


SIM = ["simulate", "--controller", "passive"]


@pytest.mark.parametrize("argv, name", [
    (SIM + ["--dt", "-1e-3"], "--dt"),
    (SIM + ["--dt", "-inf"], "--dt"),
    (SIM + ["--road-class", "-3e-4"], "--road-class"),
    (SIM + ["--dt", "1e-9"], "--dt"),
    (SIM + ["--dt", "1e-300"], "--dt"),
    (SIM + ["--speed", "1e-300"], "--speed"),
    (SIM + ["--speed", "1e300"], "--speed"),
    (SIM + ["--duration", "1e6"], "--duration"),
    (SIM + ["--duration", "1e6", "--allow-long"], "--duration"),    # the memory, whatever the flag
    (SIM + ["--duration", "1e305", "--allow-long"], "--duration"),
    (["reproduce", "--n-roads", "1000000000"], "--n-roads"),
    (["reproduce", "--n-roads", "1000000000", "--allow-long"], "--n-roads"),
    (["reproduce", "--dt", "1e-300"], "--dt"),
    (["reproduce", "--speed", "-1e3"], "--speed"),
    (["poles", "--controller", "passive", "--dt", "-1e-3"], "--dt"),
])
def test_cli_refuses_sizes_in_one_line_before_anything_runs(argv, name, tmp_path):
    out = tmp_path / "never"
    rc, stdout, stderr = _run(argv + ([] if argv[0] == "poles" else ["--out", str(out)]))
    assert rc == 2 and stdout == ""
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxsusp: error: ") and name in lines[0], stderr
    assert not out.exists()


def _unwritable_dir(tmp_path):
    path = tmp_path / "read-only"
    path.mkdir()
    path.chmod(0o500)
    if os.access(path, os.W_OK):       # root writes anyway: a directory no one can create files in
        return "/proc"
    return str(path)


def test_an_unwritable_out_fails_before_the_simulation(tmp_path, monkeypatch):
    monkeypatch.setattr(js, "simulate", _never)
    monkeypatch.setattr("jaxsusp.reproduce.reproduce", _never)
    out = _unwritable_dir(tmp_path)
    for argv in (SIM + ["--duration", "3", "--warmup", "1"], ["reproduce", "--n-roads", "4"]):
        rc, stdout, stderr = _run(argv + ["--out", out])
        assert rc == 1 and stdout == "" and "--out" in stderr and len(stderr.strip().splitlines()) == 1, stderr


def test_a_writable_out_is_left_as_it_was(tmp_path, monkeypatch):
    monkeypatch.setattr(js, "simulate", _never)
    with pytest.raises(Reached):
        _run(SIM + ["--duration", "0.1", "--warmup", "0", "--out", str(tmp_path / "o")])
    assert os.listdir(tmp_path / "o") == []


def test_allow_long_and_repair_reach_the_library(tmp_path, monkeypatch):
    import jaxsusp.reproduce
    import jaxsusp.sweep
    import jaxsusp.tune

    seen = {}

    def record(name):
        def fake(*args, **kwargs):
            seen[name] = kwargs
            raise Reached
        return fake

    monkeypatch.setattr(jaxsusp.sweep, "run_sweep", record("sweep"))
    monkeypatch.setattr(jaxsusp.tune, "run_recipe", record("tune"))
    monkeypatch.setattr(jaxsusp.reproduce, "reproduce", record("reproduce"))
    monkeypatch.setattr(js, "simulate", record("simulate"))
    for flags in ([], ["--allow-long"]):
        for argv in (["sweep", "s.toml", *flags, "--repair"], ["tune", "r.toml", *flags],
                     ["reproduce", "--n-roads", "4", *flags], SIM + ["--duration", "0.1", "--warmup", "0", *flags]):
            with pytest.raises(Reached):
                _run(argv + ["--out", str(tmp_path / argv[0])])
        assert {name: kw["allow_long"] for name, kw in seen.items()} == dict.fromkeys(
            ("sweep", "tune", "reproduce", "simulate"), bool(flags))
        assert seen["sweep"]["repair"] is True


def test_the_comparison_refuses_its_size_naming_the_setting(tmp_path):
    with pytest.raises(limits.LimitError, match=r"\bn_roads\b"):
        ReproduceConfig(n_roads=1_000_000_000).validate().check_size()
    with pytest.raises(limits.LimitError, match=r"\bn_roads\b"):
        reproduce(str(tmp_path / "never"), ReproduceConfig(n_roads=1_000_000_000), progress=False)
    for bad, name in ((dict(dt=1e-300), "dt"), (dict(speed=1e300), "speed")):
        with pytest.raises(limits.LimitError, match=rf"\b{name}\b"):
            ReproduceConfig(**bad).validate()
    assert not (tmp_path / "never").exists()
