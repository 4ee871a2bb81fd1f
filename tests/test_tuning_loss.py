"""The tuning loss: its gradient against finite differences, the force-rate penalty, each road on its own plant
variant."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import tune
from tuning_helpers import small


@pytest.mark.slow
@pytest.mark.parametrize("family, names", [
    ("skyhook", ("c_sky", "vehicle.c1")),
    ("lqr", ("w_acc", "w_tyre")),
    ("psmc", ("k1", "k0", "T", "R", "eta", "eps", "rate", "centres", "widths", "ref_hz")),
    ("passive", ("vehicle.c1", "vehicle.ks")),
])
def test_loss_gradient_matches_finite_differences(family, names):
    # LQR with the force-rate penalty active (its RMS rate is ~100 kN/s), so that term is checked too
    extra = dict(weights=tune.LossWeights(force_rate=1.0, force_rate_limit=3e4)) if family == "lqr" else {}
    # the problem shapes of the variants test below, test_checkpoint_resumes_exactly and
    # test_nan_gradient_stops_with_the_step_named: one compiled passive reference for all of them
    p = small(family, names, duration=2.0, warmup=0.5, batch=4, n_val=4, speeds=(20.0,), checkpoint_every=200,
              **extra)
    stream, scale = tune.draw_roads(p, jax.random.PRNGKey(3), p.batch)
    raw = {n: 0.1 * jax.random.normal(jax.random.PRNGKey(i), jnp.shape(v)) for i, (n, v) in
           enumerate(tune.initial_raw(p).items())}
    # compiled whole (as the tuner's programs are): the controller design (LQR's Riccati iterations,
    # PSMC's factory) is then one program, not hundreds of eager operations and their gradients
    f = jax.jit(lambda r: tune.loss_and_metrics(p, r, stream, scale)[0])
    g = jax.jit(jax.grad(f))(raw)
    # forward mode (not for PSMC's 79 scalars: one tangent each would make this the suite's slowest
    # test; bench_gradient.py compares the two modes on PSMC at 4-64 parameters): for Skyhook and the
    # passive car its program's loss (the primal beside the tangents) is also the loss the finite
    # differences take, so the loss alone is not compiled a third time (LQR's forward pass carries
    # its tangents through the Riccati design: four runs of it cost more than compiling the loss)
    forward = None if family == "psmc" else jax.jit(lambda r: tune.gradient(p, r, stream, scale, "forward"))
    value = f if family in ("psmc", "lqr") else (lambda r: forward(r)[0])  # noqa: E731
    for n in names:                    # a directional derivative per parameter group
        d = jax.random.normal(jax.random.PRNGKey(99), jnp.shape(raw[n]))
        h = 1e-6
        plus = dict(raw, **{n: raw[n] + h * d})
        minus = dict(raw, **{n: raw[n] - h * d})
        fd = (value(plus) - value(minus)) / (2 * h)
        np.testing.assert_allclose(float(jnp.sum(g[n] * d)), float(fd), rtol=2e-3, atol=1e-9, err_msg=n)
    # forward mode agrees with reverse mode
    if forward is not None:
        _, gf = forward(raw)
        for n in names:
            np.testing.assert_allclose(gf[n], g[n], rtol=1e-6, atol=1e-12, err_msg=n)

def test_force_rate_penalty_is_off_by_default_and_smooth_above_its_bound():
    p = tune.TuningProblem(family="lqr", names=("w_force",), base_vehicle=None, base_controller=None,
                           weights=tune.LossWeights())
    m = {k: jnp.asarray([1.0]) for k in ("heave_acc_wk_rms", "pitch_acc_we_rms", "roll_acc_we_rms")}
    m.update(travel_excess_rms=jnp.zeros(1), tyre_load_ratio=jnp.asarray([0.2]), force_excess_rms=jnp.zeros(1))
    scale = {a: jnp.ones(1) for a in ("heave", "pitch", "roll")}
    loss = lambda w, rate: float(tune.loss_from_metrics(dataclasses.replace(p, weights=w), dict(  # noqa: E731
        m, force_rate_rms=jnp.asarray([rate])), scale))
    base = loss(tune.LossWeights(), 0.0)
    assert loss(tune.LossWeights(), 1e7) == base                    # weight 0: no term
    on = tune.LossWeights(force_rate=1.0, force_rate_limit=1e5)
    assert loss(on, 5e4) - base < 1e-6                               # inside the bound: ~0
    assert loss(on, 2e5) - base == pytest.approx(100.0, rel=1e-3)    # 100 % over: 1e2 (excess / bound)^2
    with pytest.raises(ValueError, match="LossWeights.force_rate_limit"):
        tune.check_weights(tune.LossWeights(force_rate_limit=0.0))


@pytest.mark.slow
def test_each_road_is_driven_by_its_variant_and_normalised_by_that_variants_passive_car():
    import jaxsusp as js
    kw = dict(duration=2.0, warmup=0.5, batch=4, n_val=4, speeds=(20.0,), checkpoint_every=200)
    p = small("skyhook", ("c_sky",), variants=(("m", (1300.0, 1900.0)),), **kw)
    ref = p.reference["heave"][20.0]
    assert len(ref) == 2 and ref[0] > ref[1] * 1.05          # the lighter body rides rougher (passive)
    stream, scale = tune.draw_roads(p, jax.random.PRNGKey(5), 4)
    np.testing.assert_array_equal(np.asarray(scale["heave"]), [ref[0], ref[0], ref[1], ref[1]])
    # the metrics of the tuner's loss program (compiled for the validation below, on as many roads)
    tuner, raw0 = tune.Tuner(p), tune.initial_raw(p)
    vehicle, ctrl = tune.apply(p, raw0)
    m = tuner.value(raw0, stream, scale)[1]
    for j, mass in enumerate((1300.0, 1900.0)):     # each half of the batch alone, on its own car
        half = jax.tree_util.tree_map(lambda a: a[..., 2 * j:2 * j + 2] if jnp.ndim(a) else a, stream)  # cars last
        alone = js.simulate_metrics(vehicle.replace(m=jnp.asarray(mass)), ctrl, half, p.dt,
                                    warmup=p.warmup, bands=(), checkpoint_every=p.checkpoint_every,
                                    travel_limit=p.weights.travel_limit, force_limit=p.weights.force_limit)
        for k in ("heave_acc_wk_rms", "tyre_load_ratio", "susp_defl_peak"):
            np.testing.assert_allclose(np.asarray(m[k])[2 * j:2 * j + 2], np.asarray(alone[k]), rtol=1e-12, err_msg=k)
    # the controller keeps its design car: Skyhook's model is the nominal car's, whatever the plant
    assert float(ctrl.model.m) == float(p.base_vehicle.m)
    # one variant at the car's own value is the problem without variants (loss and gradient)
    one = small("skyhook", ("c_sky",), variants=(("m", (float(p.base_vehicle.m),)),), **kw)
    none = small("skyhook", ("c_sky",), **kw)
    np.testing.assert_allclose(one.reference["heave"][20.0][0], none.reference["heave"][20.0], rtol=1e-12)
    raw, key5 = {"c_sky": jnp.asarray(0.3, jnp.float64)}, jax.random.PRNGKey(5)   # typed as initial_raw's
    # the tuners' gradient programs (the one without variants is test_checkpoint_resumes_exactly's)
    (l1, g1), (l0, g0) = (tune.Tuner(q).grads["reverse"](raw, *tune.draw_roads(q, key5, 4)) for q in (one, none))
    np.testing.assert_allclose(float(l1), float(l0), rtol=1e-12)
    np.testing.assert_allclose(float(g1["c_sky"]), float(g0["c_sky"]), rtol=1e-10)
    # the per-variant validation report: each variant's loss and comfort ratio on its own roads
    rows = tuner.validation_by_variant(raw0)
    assert [r["m"] for r in rows] == [1300.0, 1900.0]
    loss, _ = tuner.validation(raw0)
    np.testing.assert_allclose(np.mean([r["loss"] for r in rows]), loss, rtol=1e-12)   # equal shares
    assert all(0.2 < r["heave_ratio"] < 1.5 for r in rows)
