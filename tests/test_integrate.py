"""jaxsusp.integrate: the step's bounds for a car (check_step, which VehicleParams.validate(dt) runs)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

import jaxsusp as js
from jaxsusp.integrate import check_step
from errors import raises_naming

CAR = js.VehicleParams.paper()


def test_a_fine_step_passes_and_a_coarse_one_names_its_bound():
    check_step(CAR, 1e-3)
    with raises_naming(ValueError, "dt", "0.002", "0.00156", "damper_eps"):
        check_step(CAR, 2e-3)
    soft = CAR.replace(damper_eps=1e-2)            # a gentler slope at rest: the wheel-hop mode bounds dt
    with raises_naming(ValueError, "dt", "0.01", "0.00653"):
        check_step(soft, 1e-2)


def test_the_bound_at_rest_and_the_batch_element_are_named():
    stiff = CAR.replace(c3=jnp.asarray([350.0, 350.0, 5000.0]))
    with raises_naming(ValueError, "dt", "damper_eps", "batch element 2"):
        check_step(stiff, 1.5e-3)


def test_validate_runs_the_same_check():
    for dt in (1e-2, -1.0, float("nan")):
        with pytest.raises(ValueError) as direct:
            check_step(CAR, dt)
        with pytest.raises(ValueError) as through:
            CAR.validate(dt)
        assert str(through.value) == str(direct.value)


def test_a_lag_shorter_than_the_step_and_a_traced_step_are_refused():
    with raises_naming(ValueError, "actuator_tau", "0.0005", "dt = 0.001"):
        check_step(CAR.replace(actuator_tau=jnp.asarray(5e-4)), 1e-3)
    check_step(CAR.replace(actuator_tau=jnp.asarray(0.0)), 1e-3)          # 0: the ideal actuator
    with raises_naming(ValueError, "dt"):
        jax.jit(lambda dt: check_step(CAR, dt))(1e-3)
