"""jaxsusp.native.layout: what the kernel runs (the engine choice, the controllers it takes and those
it leaves to XLA) and the rows it reads (shared constants read as a tile's own rows)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import native
from native_cases import CAR, DT, NEEDS_KERNEL, PASSIVE, assert_close, both, roads
from errors import raises_naming

pytestmark = NEEDS_KERNEL


def test_auto_uses_native_where_it_can():
    q = roads(2, 0.3)
    auto = js.simulate_metrics(CAR, PASSIVE, q, DT)
    nat = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native")
    for k in auto:
        np.testing.assert_array_equal(np.asarray(auto[k]), np.asarray(nat[k]), err_msg=k)
    psmc = js.controllers.psmc(CAR)
    assert "actuator" in native.unsupported(CAR.replace(actuator_tau=0.01), PASSIVE, jnp.float32)
    lagged = js.controllers.psmc(CAR, model_actuator_tau=0.01)       # designed for a lag the plant lacks
    assert "designed for the ideal actuator" in native.unsupported(CAR, lagged, jnp.float32)
    assert "tyre" in native.unsupported(CAR.replace(tyre_liftoff=True), psmc, jnp.float32)
    assert "float32 and float64" in native.unsupported(CAR, PASSIVE, jnp.float16)
    for c in (PASSIVE, psmc, js.controllers.skyhook(2000.0), js.controllers.lqr(CAR)):
        assert native.unsupported(CAR, c, jnp.float32) is None


def test_a_controller_subclass_and_a_ragged_chunk_are_not_taken_natively():
    class Pushing(type(PASSIVE)):
        def update(self, state, obs):
            return jnp.full_like(obs.q, 100.0), state

    sim = __import__("importlib").import_module("jaxsusp.engine.select")
    assert sim.native_engine("auto", CAR, PASSIVE, jnp.float64)
    assert not sim.native_engine("auto", CAR, Pushing(), jnp.float64)     # its update is not u = 0
    q = roads(2, 0.3)
    with raises_naming(ValueError, "chunk_steps", "3", "2 steps"):
        js.simulate_metrics(CAR, PASSIVE, q, DT, control_dt=2 * DT, chunk_steps=3)


def test_engine_option_is_checked():
    q = roads(2, 0.3)
    with raises_naming(ValueError, "engine", "'fast'", "'auto'", "'xla'", "'native'"):
        js.simulate_metrics(CAR, PASSIVE, q, DT, engine="fast")

    class Gentle(js.controllers.Skyhook):
        pass

    with raises_naming(ValueError, "engine", "'native'", "Gentle"):
        js.simulate_metrics(CAR, Gentle(**vars(js.controllers.skyhook(2000.0))), q, DT, engine="native")
    with raises_naming(ValueError, "engine", "tyre_liftoff"):
        js.simulate_metrics(CAR.replace(tyre_liftoff=True), PASSIVE, q, DT, engine="native")


@pytest.mark.slow
def test_designed_controllers_run_natively_as_the_sweeps_build_them():
    # the sweeps wrap every grid point's controller in controllers.designed (its design computed once)
    sim = __import__("importlib").import_module("jaxsusp.engine.select")
    psmc = js.controllers.designed(js.controllers.psmc(CAR))
    assert sim.native_engine("auto", CAR, psmc, jnp.float64)
    q = roads(2, 0.5, road_class="C")
    # (without the filters, which do not depend on the law: a smaller XLA program)
    assert_close(*both(q, controller=psmc, weighted=False, bands=()), rtol=1e-9, atol=1e-12)
    # batched memberships: their count is the last axis of the caller's layout
    c = js.controllers.psmc(CAR)
    wide = c.replace(centres=jnp.zeros((2, 3, 2, 11)), widths=jnp.ones((2, 3, 2, 11)))
    assert "1 to 9 fuzzy memberships" in native.unsupported(CAR, wide, jnp.float64)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["skyhook", "lqr", "psmc"])
def test_a_tile_of_shared_constants_gives_what_a_tile_of_its_own_rows_gives(name):
    # 128 cars on one road: the first tile's lanes share the controller's constants (the kernel reads
    # lane 0's for all), the second's do not (the last car's u_max differs by 1 N), so its other cars
    # run the per-lane rows with the same values; they must give the first tile's results exactly
    # (and so must the kernel's adjoint, which reads the constants the same way)
    q = roads(1, 0.6, road_class="C")[0]
    masses = jnp.full((128,), CAR.m)
    u_max = jnp.full((128,), 3000.0).at[127].set(2999.0)
    make = {"skyhook": lambda u: js.controllers.skyhook(4000.0, u_max=u),
            "lqr": lambda u: js.controllers.lqr(CAR, u_max=u),
            "psmc": lambda u: js.controllers.psmc(CAR, u_max=u)}

    def run(m, u):
        return js.simulate_metrics(CAR.replace(m=m), make[name](u), q, DT, engine="native")

    def same_in_both_tiles(w, what):
        w = np.asarray(w)
        np.testing.assert_array_equal(w[1:64], np.broadcast_to(w[0], w[1:64].shape), err_msg=what)
        np.testing.assert_array_equal(w[64:127], np.broadcast_to(w[0], w[64:127].shape), err_msg=what)

    m = run(masses, u_max)
    assert float(np.asarray(m["force_rms"])[0]) > 10.0                 # the law acts
    for k in m:
        same_in_both_tiles(m[k], k)

    def loss(m, u):
        out = run(m, u)
        return jnp.sum(out["heave_acc_rms"] + 1e-4 * out["force_rms"])

    g_m, g_u = jax.jit(jax.grad(loss, argnums=(0, 1)))(masses, u_max)     # one program (not two, eager)
    assert float(np.abs(np.asarray(g_m)[0])) > 0
    same_in_both_tiles(g_m, "d/dm")
    same_in_both_tiles(g_u, "d/du_max")
