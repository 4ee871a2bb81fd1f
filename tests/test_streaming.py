"""Metrics accumulated inside the rollout equal the offline metrics of the recorded trajectory."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js

CAR = js.VehicleParams.paper()


@pytest.mark.parametrize("controller", [js.controllers.passive(), js.controllers.skyhook(4000.0, ideal=True)],
                         ids=["passive", "skyhook-ideal"])
def test_streaming_equals_offline_summary(controller):
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    q = jax.vmap(lambda k: js.road.iso8608(k, "C", 20.0, 4.0, 1e-3))(keys)
    tr = js.simulate(CAR, controller, q, 1e-3)
    offline = js.metrics.summary(tr, CAR, warmup=1.0)
    stream = js.simulate_metrics(CAR, controller, q, 1e-3, warmup=1.0)
    assert set(offline) <= set(stream)
    for k in offline:
        np.testing.assert_allclose(stream[k], offline[k], rtol=1e-9, atol=1e-12, err_msg=k)
    assert np.all(np.asarray(stream["diverged"]) == 0)
    # the streaming band RMS is a filter-bank estimate of the Welch band energy
    f, pxx = js.metrics.welch(tr.body_accel[..., 1000:, 0], 1000.0, nperseg=1024)
    welch_band = np.sqrt(np.asarray(js.metrics.band_power(f, pxx, 10.0, 20.0)))
    np.testing.assert_allclose(stream["heave_acc_band_10_20_rms"], welch_band, rtol=0.25)


def test_divergence_is_flagged_not_averaged():
    q = jnp.zeros((2, 1001, 4)).at[1, 100:, 0].set(5.0)     # a 5 m cliff under one wheel
    out = js.simulate_metrics(CAR, js.controllers.passive(), q, 1e-3)
    assert out["diverged"].tolist() == [0.0, 1.0]
    assert int(out["diverged_step"][1]) > 100 and int(out["diverged_step"][0]) == -1
    assert np.isnan(out["heave_acc_rms"][1]) and np.isfinite(out["heave_acc_rms"][0])


def test_streaming_gradient_is_finite_and_matches_fd():
    q = js.road.iso8608(jax.random.PRNGKey(3), "C", 20.0, 2.0, 1e-3)
    loss = lambda c: js.simulate_metrics(CAR, js.controllers.skyhook(c, ideal=True), q, 1e-3,  # noqa: E731
                                         warmup=0.5, checkpoint_every=100)["heave_acc_wk_rms"]
    g = jax.grad(loss)(3000.0)
    h = 3000.0 * 5e-6
    np.testing.assert_allclose(g, (loss(3000.0 + h) - loss(3000.0 - h)) / (2 * h), rtol=1e-4)


def test_roads_generated_inside_the_rollout_equal_precomputed_roads():
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    speeds = jnp.array([10.0, 20.0, 27.3, 15.0])
    offline = jnp.stack([js.road.iso8608(keys[i], "C", speeds[i], 2.0, 1e-3) for i in range(4)])
    ctrl = js.controllers.skyhook(4000.0, ideal=True)
    a = js.simulate_metrics(CAR, ctrl, offline, 1e-3, warmup=0.5)
    b = js.simulate_metrics(CAR, ctrl, js.road.iso8608_stream(keys, "C", speeds, 2.0, 1e-3), 1e-3,
                            warmup=0.5, chunk_steps=300)
    for k in ("heave_acc_rms", "roll_acc_peak", "tyre_load_ratio", "heave_acc_wk_rms"):
        np.testing.assert_allclose(b[k], a[k], rtol=1e-12, err_msg=k)


def test_warmup_leaving_no_sample_says_so():
    import types

    message = r"warmup = 0\.9999 s leaves no sample after the warm-up: it is 1000 steps of dt = 0\.001 s"
    with pytest.raises(ValueError, match=message):
        js.streaming.streaming_summary(CAR, 1000, 1e-3, warmup=0.9999)
    with pytest.raises(ValueError, match=message):
        js.metrics.summary(types.SimpleNamespace(t=np.zeros(1001), dt=1e-3), CAR, warmup=0.9999)
