"""A run continued from a trajectory (jaxsusp.engine.continuation): in segments it equals the run in one
piece; a trajectory of another run is refused before compiling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from engine_cases import CAR, rough
from errors import raises_naming


@pytest.mark.slow
@pytest.mark.parametrize("tau", [None, 0.01])
def test_a_run_in_segments_equals_the_run_in_one_piece(tau):
    # PSMC with a clock (its sigma statistics from 0.3 s, the split at 0.4 s) on two roads, with and
    # without an actuator lag: the car, the controller's state, the delivered force and the time
    car = CAR if tau is None else CAR.replace(actuator_tau=jnp.asarray(tau))
    ctl = js.controllers.psmc(car, stats_after=0.3)
    q = jnp.stack([rough(jax.random.PRNGKey(i), 1001, scale=0.02) for i in range(2)])
    whole = js.simulate(car, ctl, q, 1e-3)
    first = js.simulate(car, ctl, q[:, :401], 1e-3)
    rest = js.simulate(car, ctl, q[:, 400:], 1e-3, continue_from=first)
    np.testing.assert_allclose(rest.t, whole.t[400:], rtol=1e-12)
    for name in ("x", "u", "command", "body_accel"):
        np.testing.assert_allclose(getattr(rest, name), getattr(whole, name)[:, 400:], rtol=1e-12, atol=1e-12,
                                   err_msg=name)
    for a, b in zip(jax.tree_util.tree_leaves(rest.controller_state), jax.tree_util.tree_leaves(whole.controller_state)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    assert float(jnp.max(jnp.abs(first.u))) > 100.0           # the controller was doing something


@pytest.mark.slow
def test_continue_from_is_checked_before_compiling():
    # the first segment of the case tau = None above (the same program)
    ctl = js.controllers.psmc(CAR, stats_after=0.3)
    first = js.simulate(CAR, ctl, jnp.stack([rough(jax.random.PRNGKey(i), 1001, scale=0.02) for i in range(2)])[:, :401],
                        1e-3)
    q = jnp.zeros((2, 11, 4))
    with raises_naming(ValueError, "x0", "continue_from"):
        js.simulate(CAR, ctl, q, 1e-3, x0=jnp.zeros(14), continue_from=first)
    with raises_naming(ValueError, "continue_from", "0.001", "0.0005"):
        js.simulate(CAR, ctl, q, 5e-4, continue_from=first)
    with raises_naming(ValueError, "continue_from", "(2,)", "(3, 2)"):
        js.simulate(CAR, ctl, jnp.zeros((3, 2, 11, 4)), 1e-3, continue_from=first)
    with raises_naming(ValueError, "continue_from", "controller"):
        js.simulate(CAR, js.controllers.skyhook(3000.0), q, 1e-3, continue_from=first)
    with raises_naming(TypeError, "continue_from", "dict"):
        js.simulate(CAR, ctl, q, 1e-3, continue_from={})
