"""jaxsusp.native.derivatives and the adjoint of jaxsusp.native.calls: reverse mode is the kernel's own
adjoint and equals the XLA engine's; forward mode, batched or not, and a differentiated road are the XLA
engine's."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import native
from native_cases import BARS, CAR, CONTROLLERS, DT, NEEDS_KERNEL, PASSIVE, every_metric, roads

pytestmark = NEEDS_KERNEL


#: the PSMC cases of one structure, one batch (car and controller leaves batched, one road each), so
#: that one XLA reverse-mode compile checks them all: the adaptive law's projection onto |w| <= M0
#: active from the first steps (weights that grow fast against a small bound) and from part way,
#: and the article's law ("psmc": lowpass reference, sat, u_max) on a car with front and rear
#: anti-roll bars in the plant and in its nominal model (the gradients with respect to both bars)
PSMC_BATCH = ("psmc-projected", "psmc-projected-later", "psmc-bars")


def _psmc_batch():
    def stack(*trees):
        return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)

    cars = stack(CAR, CAR, BARS)
    ctrls = stack(CONTROLLERS["psmc-projected"](), CONTROLLERS["psmc-projected-later"](), js.controllers.psmc(BARS))
    return cars, ctrls


ADJOINT_CASES = {
    # the passive car with anti-roll bars (their gradients in the finite-difference direction too)
    "passive": lambda: (BARS, PASSIVE),
    **{k: (lambda k=k: (CAR, CONTROLLERS[k]())) for k in ("skyhook", "skyhook-ideal", "lqr",
                                                          "psmc-sign-zero-groundhook")},
    "psmc-batch": _psmc_batch,
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(ADJOINT_CASES))
def test_reverse_mode_is_the_kernels_adjoint_and_equals_the_xla_engines(name):
    q = roads(3, 0.4, road_class="C")
    kw = dict(warmup=0.1, travel_limit=0.01, force_limit=300.0)
    if name.startswith("psmc"):
        # the XLA reverse mode without the ISO weighting and band filters (they double its compile):
        # their adjoint acts on the body's accelerations whatever the law, and the smooth laws'
        # cases check it against finite differences
        kw.update(weighted=False, bands=())
    if name == "psmc-sign-zero-groundhook":
        kw["control_dt"] = 2 * DT                     # the force held over two steps
    car, ctrl = ADJOINT_CASES[name]()

    def loss(car, c, engine):
        return every_metric(js.simulate_metrics(car, c, q, DT, engine=engine, **kw))

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2)
    assert "jaxsusp_rollout_vjp" in str(jax.make_jaxpr(functools.partial(grad, engine="auto"))(car, ctrl))
    if name in ("passive", "skyhook", "skyhook-ideal", "lqr"):
        # the smooth laws against central differences of the native value (cheaper than the XLA
        # engine's reverse mode, which the PSMC cases compile: their fuzzy system, sign law and
        # projection are checked leaf by leaf)
        g = grad(car, ctrl, "auto")
        leaves, tdef = jax.tree_util.tree_flatten((car, ctrl))
        gl = jax.tree_util.tree_leaves(g)
        real = [jnp.issubdtype(jnp.result_type(v), jnp.floating) for v in leaves]
        d = [jax.random.normal(jax.random.PRNGKey(i), jnp.shape(v)) * (jnp.abs(v) + 1e-3) if r else v
             for i, (v, r) in enumerate(zip(leaves, real))]
        f = jax.jit(lambda *ls: loss(*tdef.unflatten(ls), "auto"))
        h = 1e-6
        plus = [v + h * e if r else v for v, e, r in zip(leaves, d, real)]
        minus = [v - h * e if r else v for v, e, r in zip(leaves, d, real)]
        fd = (f(*plus) - f(*minus)) / (2 * h)
        dot = sum(jnp.sum(a * e) for a, e, r in zip(gl, d, real) if r)
        np.testing.assert_allclose(float(dot), float(fd), rtol=1e-5)
        return
    native_g, xla_g = grad(car, ctrl, "auto"), grad(car, ctrl, "xla")
    checked = 0
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(xla_g), jax.tree_util.tree_leaves(native_g)):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype.kind != "f":
            continue
        scale = float(np.max(np.abs(a))) if a.size else 0.0
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-9 * scale + 1e-300, err_msg=jax.tree_util.keystr(path))
        checked += scale > 0
    assert checked >= 8                               # the car's constants and the law's own
    if name == "psmc-batch":
        # the bars' gradients (plant and nominal model; batch element 2) are there and equal too, each
        # to 1e-9 of itself (the adjoint of the plant's bars is the passive car's as well)
        g_car, g_ctrl = xla_g
        bars = [g_car.arb_front, g_car.arb_rear, g_ctrl.model.arb_front, g_ctrl.model.arb_rear]
        bars_native = [native_g[0].arb_front, native_g[0].arb_rear, native_g[1].model.arb_front,
                       native_g[1].model.arb_rear]
        for a, b in zip(bars, bars_native):
            a, b = float(np.asarray(a)[2]), float(np.asarray(b)[2])
            assert a != 0
            np.testing.assert_allclose(b, a, rtol=1e-9)


@pytest.mark.slow
def test_forward_mode_and_a_differentiated_road_are_the_xla_engines():
    keys = jax.random.split(jax.random.PRNGKey(4), 2)
    stream = js.road.iso8608_stream(keys, "C", 20.0, 0.4, DT)
    q = roads(2, 0.4, road_class="C")

    def loss(c_sky, road, engine):
        # without the filters (a smaller XLA program; their derivatives are the reverse-mode tests')
        m = js.simulate_metrics(CAR, js.controllers.skyhook(c_sky, u_max=1500.0), road, DT, engine=engine,
                                weighted=False, bands=())
        return jnp.mean(m["heave_acc_rms"]) + 1e-4 * jnp.mean(m["force_rms"])

    c = jnp.asarray(3000.0)
    # each derivative one compiled program (jit): the adjoint, on the road the kernel draws
    g = float(jax.jit(jax.grad(loss), static_argnums=2)(c, stream, "auto"))
    # forward mode differentiates the same road: the stream's samples as the kernel draws them (the
    # tangents batched, as jacfwd and tune's forward mode batch them: linear_call's batching rule)
    batched = jax.jit(lambda c: jax.vmap(lambda v: jax.jvp(lambda c: loss(c, stream, "auto"), (c,), (v,))[1])(
        jnp.ones(2)))(c)
    np.testing.assert_allclose(np.asarray(batched), g, rtol=1e-10)
    # a road that is differentiated: the XLA engine's derivatives whole
    road_grad = jax.jit(jax.grad(loss, argnums=1), static_argnums=2)
    np.testing.assert_array_equal(np.asarray(road_grad(c, q, "auto")), np.asarray(road_grad(c, q, "xla")))


def _stream_loss(car, c, road):
    m = js.simulate_metrics(car, c, road, DT, warmup=0.05, travel_limit=0.01, force_limit=300.0)
    return every_metric(m)


#: one function for both layouts: the program of the samples given as an array is compiled once
_stream_grad = jax.jit(jax.value_and_grad(_stream_loss, argnums=(0, 1)))


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["delayed", "independent"])
def test_adjoint_of_a_stream_replays_the_tracks_the_forward_pass_drew(layout):
    # the gradient's forward pass draws the road and keeps only its tracks (two of them delayed: the
    # replay rebuilds the rear wheels); value and gradient must be those on the stream's samples
    # given as an array (cars of three speeds: three rear delays and fractions). The kernel's results
    # are the same; the two programs' XLA parts (the statistics' finalisation) may round differently
    keys = jax.random.split(jax.random.PRNGKey(11), 3)
    stream = js.road.iso8608_stream(keys, "C", jnp.array([9.7, 20.0, 33.3]), 0.3, DT, layout=layout)
    samples = native.road_samples(stream, jnp.float64)
    ctrl = js.controllers.psmc(CAR, u_max=800.0)
    grad = _stream_grad
    v_stream, g_stream = grad(CAR, ctrl, stream)
    v_given, g_given = grad(CAR, ctrl, jnp.moveaxis(samples, -1, 0))
    np.testing.assert_allclose(float(v_stream), float(v_given), rtol=1e-14)
    checked = 0
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(g_given), jax.tree_util.tree_leaves(g_stream)):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype.kind == "f":
            scale = float(np.max(np.abs(a))) if a.size else 0.0
            np.testing.assert_allclose(b, a, rtol=0, atol=1e-10 * scale, err_msg=jax.tree_util.keystr(path))
            checked += scale > 0
    assert checked >= 8


def test_with_derivatives_takes_each_mode_from_its_own_function():
    """On stand-ins (no kernel): values from the native function, reverse mode from the adjoint's
    derivative, forward mode (batched over tangents too, through linear_call's batching rule) from the
    XLA function's, so that each mode is seen to come from where it should."""
    assert native.linear_call_batches()

    def values(p, c, road, x0):
        return p * jnp.sin(x0) + c * road

    def adjoint(p, c, road, x0):       # the same value, its derivatives scaled by 3
        return jax.lax.stop_gradient(values(p, c, road, x0) - 3 * values(p, c, road, x0)) + 3 * values(p, c, road, x0)

    def xla(p, c, road, x0):           # the same value, its derivatives scaled by 5
        return jax.lax.stop_gradient(values(p, c, road, x0) - 5 * values(p, c, road, x0)) + 5 * values(p, c, road, x0)

    f = native.with_derivatives(values, adjoint, xla)
    # each mode jitted: one small program each instead of an eager dispatch per operation
    p, c, road, x0 = 2.0, 0.5, 0.3, 0.7
    np.testing.assert_allclose(float(jax.jit(f)(p, c, road, x0)), float(values(p, c, road, x0)))
    g = jax.jit(jax.grad(f, argnums=(0, 3)))(p, c, road, x0)
    np.testing.assert_allclose(g, (3 * np.sin(x0), 3 * p * np.cos(x0)), rtol=1e-12)
    tangent = jax.jit(lambda p: jax.jvp(lambda p: f(p, c, road, x0), (p,), (1.0,))[1])(p)
    np.testing.assert_allclose(float(tangent), 5 * np.sin(x0), rtol=1e-12)
    batched = jax.jit(jax.vmap(lambda t: jax.jvp(lambda p: f(p, c, road, x0), (p,), (t,))[1]))(jnp.asarray([1.0, 2.0]))
    np.testing.assert_allclose(np.asarray(batched), 5 * np.sin(x0) * np.asarray([1.0, 2.0]), rtol=1e-12)
    # a differentiated road: the XLA function's derivatives whole, in both modes
    np.testing.assert_allclose(float(jax.jit(jax.grad(f, argnums=2))(p, c, road, x0)), 5 * c, rtol=1e-12)
