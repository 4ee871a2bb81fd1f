"""jaxsusp.native.calls: the fused kernel's rollout statistics against the XLA engine it replaces.

Every check compares ``simulate_metrics(..., engine="native")`` with ``engine="xla"`` on the same
problem, for the passive car and the Skyhook, LQR and PSMC controllers: the kernel must give the XLA
engine's metrics to rounding (float64: 1e-9; float32: the filters' rounding), flag the same diverged
cars at the same step, and give the same result for a car wherever it sits in the batch and however
many threads run."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import native
from native_cases import BARS, CAR, CONTROLLERS, DT, NEEDS_KERNEL, PASSIVE, assert_close, both, roads

pytestmark = NEEDS_KERNEL


@pytest.mark.slow
def test_float64_matches_xla_engine_every_metric_option():
    q = roads(5, 1.5)
    a, b = both(q, warmup=0.3, travel_limit=0.02, force_limit=1000.0)
    assert q.dtype == jnp.float64 and {"travel_excess_rms", "force_excess_rms", "heave_vdv_wk"} <= a.keys()
    assert float(np.max(np.asarray(a["travel_excess_rms"]))) > 0     # the travel term is exercised
    assert_close(a, b, rtol=1e-9, atol=1e-14)


@pytest.mark.slow
def test_float64_unweighted_no_bands_and_extra_bands_and_an_initial_state():
    q = roads(3, 1.0)
    x0 = 0.01 * jax.random.normal(jax.random.PRNGKey(5), (3, 14))      # a displaced, moving start per car
    assert_close(*both(q, x0=x0, weighted=False, bands=()), rtol=1e-9, atol=1e-14)
    assert_close(*both(q, bands=((1.0, 2.0), (0.0, 30.0), (4.0, 8.0))), rtol=1e-9, atol=1e-14)


@pytest.mark.slow
def test_float32_matches_xla_engine_to_rounding():
    q = roads(6, 2.0, dtype=jnp.float32)
    assert q.dtype == jnp.float32
    a, b = both(q)
    plain = [k for k in a if "band" not in k and "_wk" not in k and "_we" not in k]
    assert_close({k: a[k] for k in plain}, {k: b[k] for k in plain}, rtol=2e-5, atol=1e-12)
    # IIR filters at 1 kHz with poles near z = 1 amplify float32 rounding: both engines are equally
    # right, and differ by a few 1e-4
    assert_close(a, b, rtol=2e-3, atol=1e-9)


@pytest.mark.slow
def test_road_stream_drawn_by_the_kernel_matches_xla_engine():
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    stream = js.road.iso8608_stream(keys, "C", 25.0, 1.0, DT)
    # the kernel draws the stream's road itself: the same threefry bits, normals equal to float32
    # rounding (test_road_noise_is_jax_randoms), so float64 metrics agree to ~1e-8, not 1e-12
    a, b = both(stream, chunk_steps=300, warmup=0.1)
    assert_close(a, b, rtol=1e-6, atol=1e-12)
    # the XLA engine's chunking does not reach the kernel: any chunk_steps, the same result
    c = js.simulate_metrics(CAR, PASSIVE, stream, DT, engine="native", chunk_steps=128, warmup=0.1)
    for k in b:
        np.testing.assert_array_equal(np.asarray(c[k]), np.asarray(b[k]), err_msg=k)
    independent = js.road.iso8608_stream(keys, "B", 12.0, 0.3, DT, layout="independent")
    assert_close(*both(independent), rtol=1e-6, atol=1e-12)


def test_road_noise_is_jax_randoms():
    keys = jax.random.split(jax.random.PRNGKey(11), 6)
    for start, length, tracks in ((0, 300, 2), (1000, 257, 4)):
        ref = np.asarray(jax.vmap(lambda k: js.road.track_noise(k, start, length, tracks, jnp.float32),
                                  out_axes=-1)(keys))
        got = np.asarray(native.road_noise(jnp.asarray(keys).T, start, length, tracks))
        ulps = np.abs(got.view(np.int32).astype(np.int64) - ref.view(np.int32).astype(np.int64))
        # the bits are JAX's; the normals differ from XLA's only where the logarithms round apart
        assert np.mean(ulps == 0) > 0.97 and ulps.max() <= 4, (np.mean(ulps == 0), ulps.max())


@pytest.mark.slow
def test_batched_vehicle_and_one_road_broadcast():
    q = roads(1, 1.0)[0]                                      # one road (T, 4) for three cars
    car = CAR.replace(m=jnp.asarray([1200.0, 1500.0, 1800.0]), c1=jnp.asarray([900.0, 1400.0, 2000.0]))
    a, b = both(q, car)
    assert np.shape(a["heave_acc_rms"]) == (3,)
    assert_close(a, b, rtol=1e-9, atol=1e-14)
    q2 = roads(6, 0.5).reshape(2, 3, -1, 4)                   # two batch axes
    a, b = both(q2, car)
    assert np.shape(b["heave_acc_rms"]) == (2, 3)
    assert_close(a, b, rtol=1e-9, atol=1e-14)


@pytest.mark.slow
def test_a_car_does_not_depend_on_batch_position_or_threads(monkeypatch):
    q = roads(200, 0.5, dtype=jnp.float32)  # 200 cars: three full tiles of 64 and a padded one of 8
    monkeypatch.setenv("JAXSUSP_NUM_THREADS", "1")
    one = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native")
    monkeypatch.setenv("JAXSUSP_NUM_THREADS", "3")       # a new compile: the thread count is static
    three = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native")
    pick = np.array([199, 3, 64, 130])
    part = js.simulate_metrics(CAR, PASSIVE, q[pick], DT, engine="native")
    for k in one:
        w = np.asarray(one[k])
        np.testing.assert_array_equal(np.asarray(three[k]), w, err_msg=k)
        np.testing.assert_array_equal(np.asarray(part[k]), w[pick], err_msg=k)


@pytest.mark.slow
def test_diverged_car_flagged_at_the_same_step():
    q = roads(3, 1.0)
    q = q.at[1, 400:, :].set(50.0)           # a 50 m step under one car: the deflection limit trips
    a, b = both(q)
    np.testing.assert_array_equal(np.asarray(b["diverged"]), [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(np.asarray(b["diverged_step"]), np.asarray(a["diverged_step"]))
    assert np.isnan(np.asarray(b["heave_acc_rms"])[1]) and np.all(np.isfinite(np.asarray(b["heave_acc_rms"])[[0, 2]]))


@pytest.mark.slow
def test_jit_and_vmap_pass_through():
    q = roads(4, 0.5, dtype=jnp.float32)
    ref = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native")
    jitted = jax.jit(lambda q: js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native"))(q)
    mapped = jax.vmap(lambda q: js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native"))(q)
    for k in ref:   # the kernel's sums are the same; XLA may fold the metrics' last divisions differently
        np.testing.assert_allclose(np.asarray(jitted[k]), np.asarray(ref[k]), rtol=1e-6, err_msg=k)
        np.testing.assert_allclose(np.asarray(mapped[k]), np.asarray(ref[k]), rtol=1e-6, err_msg=k)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_controllers_float64_match_xla_engine(name):
    q = roads(3, 1.0, road_class="C")
    kw = dict(warmup=0.2, travel_limit=0.02, force_limit=600.0)
    if name == "psmc-sign-zero-groundhook":
        kw["control_dt"] = 2 * DT                     # the force held over two steps
    a, b = both(q, controller=CONTROLLERS[name](), **kw)
    assert float(np.min(np.asarray(a["force_rms"]))) > 10.0          # the law acts
    assert float(np.max(np.asarray(a["force_excess_rms"]))) > 0.1    # and the force statistics are exercised
    assert_close(a, b, rtol=1e-9, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["passive", "psmc"])
def test_anti_roll_bars_float64_match_xla_engine(name):
    """Front and rear bars in the plant and, for PSMC, in its nominal model: the kernel's forces against
    the XLA engine's, on roads whose left and right tracks differ (the shapes and options of
    test_controllers_float64_match_xla_engine: its compiled programs). LQR's bars are in its gain, which
    the kernel reads as it reads any gain (test_psmc.py's design-model test)."""
    q = roads(3, 1.0, road_class="C")
    kw = dict(warmup=0.2, travel_limit=0.02, force_limit=600.0)
    make = {"passive": lambda car: PASSIVE, "psmc": js.controllers.psmc}[name]
    a, b = both(q, BARS, make(BARS), **kw)
    assert_close(a, b, rtol=1e-9, atol=1e-12)
    # the bars act (far above the engines' 1e-9; the active laws, which fight roll, leave them less to do)
    without = js.simulate_metrics(CAR, make(CAR), q, DT, engine="native", **kw)
    assert np.min(np.abs(np.asarray(b["roll_acc_rms"]) / np.asarray(without["roll_acc_rms"]) - 1)) > 1e-4


@pytest.mark.slow
def test_psmc_road_stream_control_period_and_batched_gains():
    keys = jax.random.split(jax.random.PRNGKey(7), 4)
    stream = js.road.iso8608_stream(keys, "C", 20.0, 1.0, DT)
    cars = CAR.replace(m=jnp.asarray([1200.0, 1500.0, 1800.0, 1600.0]))
    psmc = js.controllers.psmc(cars, k1=jnp.asarray([[4.0, 4, 4], [6, 5, 4], [3, 3, 3], [8, 8, 8]]),
                               u_max=jnp.asarray([3000.0, 2000.0, 1000.0, 3000.0]))
    # chunks of 300 steps: three whole chunks and a remainder of 100; a control period of 5 steps
    a, b = both(stream, cars, psmc, chunk_steps=300, control_dt=5 * DT, warmup=0.1)
    assert np.shape(a["heave_acc_rms"]) == (4,) and len(set(np.asarray(a["force_rms"]).round(3))) == 4
    assert_close(a, b, rtol=1e-6, atol=1e-12)       # the kernel draws the road (float32 normals)


@pytest.mark.slow
def test_psmc_float32_matches_xla_engine_to_rounding():
    q = roads(4, 1.5, road_class="C", dtype=jnp.float32)
    a, b = both(q, controller=js.controllers.psmc(CAR))
    plain = [k for k in a if "band" not in k and "_wk" not in k and "_we" not in k]
    assert_close({k: a[k] for k in plain}, {k: b[k] for k in plain}, rtol=2e-4, atol=1e-9)
    assert_close(a, b, rtol=3e-3, atol=1e-9)


@pytest.mark.slow
def test_psmc_car_does_not_depend_on_batch_position_or_threads(monkeypatch):
    q = roads(70, 0.3, road_class="C", dtype=jnp.float32)   # a full tile of 64 and a padded one of 6
    psmc = js.controllers.psmc(CAR)
    monkeypatch.setenv("JAXSUSP_NUM_THREADS", "1")
    one = js.simulate_metrics(CAR, psmc, q, DT, engine="native")
    monkeypatch.setenv("JAXSUSP_NUM_THREADS", "2")
    two = js.simulate_metrics(CAR, psmc, q, DT, engine="native")
    pick = np.array([69, 2, 64])
    part = js.simulate_metrics(CAR, psmc, q[pick], DT, engine="native")
    for k in one:
        w = np.asarray(one[k])
        np.testing.assert_array_equal(np.asarray(two[k]), w, err_msg=k)
        np.testing.assert_array_equal(np.asarray(part[k]), w[pick], err_msg=k)


@pytest.mark.slow
def test_a_nan_in_the_law_is_flagged_as_on_the_xla_engine():
    q = roads(2, 0.3, road_class="C")

    def diverged(eta, engine):
        return js.simulate_metrics(CAR, js.controllers.psmc(CAR, eta=eta), q, DT, engine=engine)["diverged"]

    eta = jnp.asarray([jnp.nan, 0.1, 0.2])       # traced: no validation catches it before the run
    for engine in ("xla", "native"):
        got = jax.jit(diverged, static_argnames="engine")(eta, engine)
        np.testing.assert_array_equal(np.asarray(got), [1.0, 1.0], err_msg=engine)
