"""The batch-last layout and the sharding (jaxsusp.engine.batching): leading batch axes, batched parameter
leaves and vmap give the loop's numbers; a design matrix is not sharded as if it were the batch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from engine_cases import CAR, rough

# every test here drives T samples, and its single-car references take scalar leaves as Python floats
# (weakly typed, like the paper car's own): the references of the three tests are two programs
T = 301


@pytest.mark.slow
def test_leading_batch_axes_equal_loop_and_vmap():
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    qs = jnp.stack([rough(k, T) for k in keys])
    ctrl = js.controllers.skyhook(2500.0)
    batched = js.simulate(CAR, ctrl, qs, 1e-3)
    vm = jax.vmap(lambda q: js.simulate(CAR, ctrl, q, 1e-3))(qs)
    for i in range(3):
        one = js.simulate(CAR, ctrl, qs[i], 1e-3)
        np.testing.assert_allclose(batched.x[i], one.x, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(batched.body_accel[i], one.body_accel, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(vm.body_accel[i], one.body_accel, rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_batched_parameter_leaves_equal_loop():
    q = rough(jax.random.PRNGKey(1), T)
    masses = jnp.array([1300.0, 1600.0, 1900.0])
    c_sky = jnp.array([[1000.0], [4000.0]])        # (2, 1) broadcasts against the masses (3,)
    tr = js.simulate(CAR.replace(m=masses), js.controllers.skyhook(c_sky), q, 1e-3)
    assert tr.x.shape == (2, 3, T, 14)
    for i in range(2):
        for j in range(3):
            one = js.simulate(CAR.replace(m=float(masses[j])), js.controllers.skyhook(float(c_sky[i, 0])), q, 1e-3)
            np.testing.assert_allclose(tr.body_accel[i, j], one.body_accel, rtol=1e-11, atol=1e-12)
    # a batched geometry leaf takes the per-car matrix path
    wheelbase = jnp.array([1.2, 1.4])
    tr = js.simulate(CAR.replace(a=wheelbase), js.controllers.passive(), q, 1e-3)
    one = js.simulate(CAR.replace(a=float(wheelbase[1])), js.controllers.passive(), q, 1e-3)
    np.testing.assert_allclose(tr.suspension_deflection[1], one.suspension_deflection, rtol=1e-11, atol=1e-14)


@pytest.mark.slow
def test_vmap_over_vehicle_leaf_with_in_axes_pytree():
    q = rough(jax.random.PRNGKey(2), T)
    ks = jnp.array([12000.0, 16000.0])
    axes = jax.tree_util.tree_map(lambda _: None, CAR).replace(ks=0)
    out = jax.vmap(lambda p: js.simulate(p, js.controllers.passive(), q, 1e-3).body_accel,
                   in_axes=(axes,))(CAR.replace(ks=ks))
    for i in range(2):
        ref = js.simulate(CAR.replace(ks=float(ks[i])), js.controllers.passive(), q, 1e-3).body_accel
        np.testing.assert_allclose(out[i], ref, rtol=1e-11, atol=1e-12)


_SHARDED_PSMC = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jaxsusp as js
assert len(jax.devices()) == 2
car = js.VehicleParams.paper()
keys = jax.random.split(jax.random.PRNGKey(0), 4)
q = jax.vmap(lambda k: js.road.iso8608(k, "C", 20.0, 0.5, 1e-3))(keys)
m = js.simulate_metrics(car, js.controllers.psmc(car), q, 1e-3)
print(json.dumps([float(v) for v in m["heave_acc_rms"]]))
"""


@pytest.mark.slow
def test_psmc_on_as_many_roads_as_its_design_matrix_has_columns_shards_correctly():
    """Regression: with 4 roads on 2 devices the batch sharding once split PSMC's (3, 4) attitude
    matrix (computed once by prepare(), no batch axis) as if its 4 columns were the 4 cars."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
    out = subprocess.run([sys.executable, "-c", _SHARDED_PSMC], env=env, check=True, timeout=300,
                         capture_output=True, text=True).stdout
    two_devices = json.loads(out.strip().splitlines()[-1])
    car = js.VehicleParams.paper()
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    q = jax.vmap(lambda k: js.road.iso8608(k, "C", 20.0, 0.5, 1e-3))(keys)
    one_device = js.simulate_metrics(car, js.controllers.psmc(car), q, 1e-3)["heave_acc_rms"]
    np.testing.assert_allclose(two_devices, np.asarray(one_device), rtol=1e-12)
