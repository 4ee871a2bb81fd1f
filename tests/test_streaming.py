"""Metrics accumulated inside the rollout equal the offline metrics of the recorded trajectory."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from errors import raises_naming

CAR = js.VehicleParams.paper()


@pytest.fixture(scope="module")
def passive_runs():
    """Five 4 s roads under the passive car, recorded and streamed with a 1 s warm-up: three of class
    C at 20 m/s (0-2), a 10 cm, 0.5 m bump at 20 m/s (3) and a 1.5 m step at 10 m/s (4), both 2 s
    in. One rollout program of each kind serves the tests below."""
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    iso = jax.vmap(lambda k: js.road.iso8608(k, "C", 20.0, 4.0, 1e-3))(keys)
    bump = js.road.bump(0.10, 0.5, 20.0, 4.0, 1e-3, start=40.0)
    step = js.road.step(1.5, 10.0, 4.0, 1e-3, start=20.0, rise_length=0.5)
    q = jnp.concatenate([iso, bump[None], step[None]])
    with pytest.warns(RuntimeWarning):                  # simulate says that the car on the step diverged
        tr = js.simulate(CAR, js.controllers.passive(), q, 1e-3)
    offline = js.metrics.summary(tr, CAR, warmup=1.0)
    stream = js.simulate_metrics(CAR, js.controllers.passive(), q, 1e-3, warmup=1.0)
    return q, tr, offline, stream


ROUGH, BUMP, STEP = slice(0, 3), 3, 4       # the roads of passive_runs
FINITE = slice(0, 4)                        # those the passive car survives


@pytest.mark.slow
@pytest.mark.parametrize("controller", [None, js.controllers.skyhook(4000.0, ideal=True)],
                         ids=["passive", "skyhook-ideal"])
def test_streaming_equals_offline_summary(controller, passive_runs):
    q, tr, offline, stream = passive_runs
    if controller is not None:
        with pytest.warns(RuntimeWarning):              # the step road
            tr = js.simulate(CAR, controller, q, 1e-3)
        offline = js.metrics.summary(tr, CAR, warmup=1.0)
        stream = js.simulate_metrics(CAR, controller, q, 1e-3, warmup=1.0)
    assert set(offline) <= set(stream)
    for k in offline:           # the step road diverges (test_offline_summary_flags_divergence_...)
        np.testing.assert_allclose(np.asarray(stream[k])[FINITE], np.asarray(offline[k])[FINITE], rtol=1e-9,
                                   atol=1e-12, err_msg=k)
    assert np.all(np.asarray(stream["diverged"])[FINITE] == 0)
    # the streaming band RMS is a filter-bank estimate of the exact band RMS of the measured
    # record's spectrum (Parseval over the FFT bins in the band). The filter skirts make it read
    # low in the one-octave 10-20 Hz band: 2-5 % with the 8th-order filters, 7-10 % with 4th order
    # (which this mean, 0.96-0.97 here, rules out); single short records scatter more
    seg = np.asarray(tr.body_accel)[ROUGH, 1000:, :]
    spec, f = np.fft.rfft(seg, axis=1), np.fft.rfftfreq(seg.shape[1], 1e-3)
    power = np.where(f == 0, 1.0, 2.0)[None, :, None] * np.abs(spec) ** 2 / seg.shape[1] ** 2
    for lo, hi in ((0.0, 5.0), (10.0, 20.0)):
        exact = np.sqrt(np.sum(power[:, (f >= lo) & (f <= hi)], axis=1))          # (roads, 3)
        est = np.stack([np.asarray(stream[js.streaming.band_name(a, (lo, hi))])[ROUGH]
                        for a in ("heave", "pitch", "roll")], -1)
        np.testing.assert_allclose(est, exact, rtol=0.3)
        if lo == 10.0:
            assert 0.95 < np.mean(est[:, 0] / exact[:, 0]) < 1.01


@pytest.mark.slow
def test_tyre_liftoff_is_counted_where_the_wheel_would_leave_the_road(passive_runs):
    """The linear tyre pulls the wheel down where a real one would leave the road: a 10 cm,
    0.5 m bump at 20 m/s throws the wheels, class C at 20 m/s on the passive car does not."""
    q, tr, offline, stream = passive_runs
    np.testing.assert_allclose(np.asarray(stream["tyre_liftoff_fraction"])[FINITE],
                               np.asarray(offline["tyre_liftoff_fraction"])[FINITE], atol=1e-12)
    contact = CAR.static_wheel_load()[:, None] - CAR.kt * np.moveaxis(np.asarray(tr.tyre_deflection[BUMP]), -1, 0)
    after = contact[:, 1000:]                                       # the samples after the warm-up
    expected = np.max(np.mean(after < 0, axis=1))
    assert np.max(np.sum(after < 0, axis=1)) > 5                    # the wheel leaves the road for > 5 ms
    assert expected == pytest.approx(float(offline["tyre_liftoff_fraction"][BUMP]))
    assert np.all(np.asarray(offline["tyre_liftoff_fraction"])[ROUGH] == 0.0)
    # the one-sided tyre: streaming equals offline, in flight the load lost is the static load only
    one_sided = CAR.replace(tyre_liftoff=True)
    with pytest.warns(RuntimeWarning):                  # the step road
        tr1 = js.simulate(one_sided, js.controllers.passive(), q, 1e-3)
    off1 = js.metrics.summary(tr1, one_sided, warmup=1.0)
    st1 = js.simulate_metrics(one_sided, js.controllers.passive(), q, 1e-3, warmup=1.0)
    for k in off1:
        np.testing.assert_allclose(np.asarray(st1[k])[FINITE], np.asarray(off1[k])[FINITE], rtol=1e-9, atol=1e-12,
                                   err_msg=k)
    assert float(off1["tyre_load_ratio"][BUMP]) < float(offline["tyre_load_ratio"][BUMP])
    np.testing.assert_allclose(np.asarray(off1["tyre_load_ratio"])[ROUGH],
                               np.asarray(offline["tyre_load_ratio"])[ROUGH], rtol=1e-9)
    # gradients through take-off and touch-down stay finite
    g = jax.grad(lambda c1: js.simulate_metrics(one_sided.replace(c1=c1), js.controllers.passive(), q[BUMP], 1e-3,
                                                checkpoint_every=100)["heave_acc_wk_rms"])(1600.0)
    assert np.isfinite(float(g)) and float(g) != 0.0


def test_divergence_is_flagged_not_averaged():
    q = jnp.zeros((2, 1001, 4)).at[1, 100:, 0].set(5.0)     # a 5 m cliff under one wheel
    out = js.simulate_metrics(CAR, js.controllers.passive(), q, 1e-3)
    assert out["diverged"].tolist() == [0.0, 1.0]
    assert int(out["diverged_step"][1]) > 100 and int(out["diverged_step"][0]) == -1
    assert np.isnan(out["heave_acc_rms"][1]) and np.isfinite(out["heave_acc_rms"][0])


@pytest.mark.slow
def test_streaming_gradient_is_finite_and_matches_fd():
    q = js.road.iso8608(jax.random.PRNGKey(3), "C", 20.0, 2.0, 1e-3)
    # the finite differences take the loss of the gradient's programs (value_and_grad): the rollout
    # is not compiled again for the value alone
    vg = jax.value_and_grad(lambda c: js.simulate_metrics(CAR, js.controllers.skyhook(c, ideal=True), q, 1e-3,
                                                          warmup=0.5, checkpoint_every=100)["heave_acc_wk_rms"])
    loss = lambda c: vg(c)[0]  # noqa: E731
    g = vg(3000.0)[1]
    h = 3000.0 * 5e-6
    np.testing.assert_allclose(g, (loss(3000.0 + h) - loss(3000.0 - h)) / (2 * h), rtol=1e-4)


@pytest.mark.slow
def test_roads_generated_inside_the_rollout_equal_precomputed_roads():
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    speeds = jnp.array([10.0, 20.0, 27.3, 15.0])
    offline = jnp.stack([js.road.iso8608(keys[i], "C", speeds[i], 2.0, 1e-3) for i in range(4)])
    ctrl = js.controllers.skyhook(4000.0, ideal=True)
    stream = js.road.iso8608_stream(keys, "C", speeds, 2.0, 1e-3)
    a = js.simulate_metrics(CAR, ctrl, offline, 1e-3, warmup=0.5, engine="xla")
    b = js.simulate_metrics(CAR, ctrl, stream, 1e-3, warmup=0.5, chunk_steps=300, engine="xla")
    for k in ("heave_acc_rms", "roll_acc_peak", "tyre_load_ratio", "heave_acc_wk_rms"):
        np.testing.assert_allclose(b[k], a[k], rtol=1e-12, err_msg=k)
    # the native kernel (engine auto) draws the stream itself: the same bits, float32 normals to rounding
    c = js.simulate_metrics(CAR, ctrl, stream, 1e-3, warmup=0.5)
    for k in ("heave_acc_rms", "roll_acc_peak", "tyre_load_ratio", "heave_acc_wk_rms"):
        np.testing.assert_allclose(c[k], a[k], rtol=1e-6, err_msg=k)


def test_warmup_leaving_no_sample_says_so():
    import types

    names = ("warmup", "0.9999")
    with raises_naming(ValueError, *names):
        js.streaming.streaming_summary(CAR, 1000, 1e-3, warmup=0.9999)
    with raises_naming(ValueError, *names):
        js.metrics.summary(types.SimpleNamespace(t=np.zeros(1001), dt=1e-3), CAR, warmup=0.9999)


@pytest.mark.slow
def test_offline_summary_flags_divergence_as_the_streaming_metrics_do(passive_runs):
    """A 1.5 m step drives the suspension past DIVERGENCE_DEFLECTION: metrics.summary flags the
    element and NaNs its statistics, at the same step as simulate_metrics; the others are untouched."""
    q, tr, offline, stream = passive_runs
    assert np.asarray(offline["diverged"]).tolist() == np.asarray(stream["diverged"]).tolist() == [0.0] * 4 + [1.0]
    assert np.asarray(offline["diverged_step"]).tolist() == np.asarray(stream["diverged_step"]).tolist()
    first = int(offline["diverged_step"][STEP])
    assert first > 0 and np.max(np.abs(np.asarray(tr.suspension_deflection[STEP, first]))) >= 1.0
    assert np.all(np.abs(np.asarray(tr.suspension_deflection[STEP, :first])) < 1.0)
    for k in offline:
        if k not in ("diverged", "diverged_step"):
            assert np.isnan(offline[k][STEP]) and np.all(np.isfinite(np.asarray(offline[k])[FINITE])), k
            np.testing.assert_allclose(np.asarray(stream[k])[FINITE], np.asarray(offline[k])[FINITE], rtol=1e-9,
                                       atol=1e-12, err_msg=k)


@pytest.mark.slow
def test_force_rate_is_the_rms_of_the_step_differences_streaming_and_offline():
    """The RMS force rate is the RMS of the command's step differences over the kept samples,
    offline at warm-up 0 and 0.5 s and streaming at 0 (streaming equals offline after a warm-up in
    test_streaming_equals_offline_summary[skyhook-ideal], whose force moves too)."""
    q = js.road.iso8608(jax.random.PRNGKey(2), "C", 20.0, 1.0, 1e-3)[None]
    ctrl = js.controllers.lqr(CAR)
    tr = js.simulate(CAR, ctrl, q, 1e-3)
    u = np.asarray(tr.u[0])                                         # (N, 4)
    for warmup in (0.0, 0.5):
        k0 = int(round(warmup / 1e-3))
        du = np.diff(u, axis=0)[max(k0, 1) - 1:]                      # differences ending at k >= max(k0, 1)
        expected = np.sqrt(np.mean(du ** 2)) / 1e-3
        assert expected > 1e3                                         # the force moves
        offline = js.metrics.summary(tr, CAR, warmup=warmup)["force_rate_rms"]
        np.testing.assert_allclose(float(offline[0]), expected, rtol=1e-9)
    stream = js.simulate_metrics(CAR, ctrl, q, 1e-3)["force_rate_rms"]
    np.testing.assert_allclose(float(stream[0]), float(js.metrics.summary(tr, CAR)["force_rate_rms"][0]), rtol=1e-9)


@pytest.mark.slow
def test_streaming_divergence_judges_every_state_like_summary():
    """A non-finite rate with finite positions is flagged at its own step, as metrics.summary
    (which checks the whole state vector) flags it; both use metrics.within_bounds."""
    from jaxsusp._tree import event_ndims, to_batch_last
    from jaxsusp.model import CarState, car_matrices, state_derivative
    from jaxsusp.simulate import Sample

    params = to_batch_last(CAR, event_ndims(CAR), (2,))
    # compiled, as inside a rollout (op by op they are ~60 one-op programs)
    init, update, finalize = map(jax.jit, js.streaming.streaming_summary(params, 10, 1e-3, weighted=False, bands=()))
    q = jnp.zeros((4, 2))
    u = jnp.zeros((4, 2))

    @jax.jit
    def sample(k, x):        # by field name: the fields Sample has (a held command too, where it has one)
        values = dict(k=jnp.asarray(k, jnp.int32), x=x, u=u, q=q, command=u,
                      dx=state_derivative(params, x, u, q, car_matrices(params)))
        return Sample(**{f: values[f] for f in Sample._fields})

    x = CarState.zeros((2,), jnp.float64)
    acc = init(sample(0, x))
    bad = x._replace(body_rate=x.body_rate.at[0, 1].set(jnp.inf))
    for k in range(11):
        acc = update(acc, sample(k, bad if k == 5 else x))
    assert np.asarray(finalize(acc)["diverged_step"]).tolist() == [-1, 5]
