"""Parameter transforms: the damper pair kept ordered for any raw value, tuned values validated."""

import jax.numpy as jnp
import pytest

from jaxsusp import tune
from tuning_helpers import fake
from errors import raises_naming


@pytest.mark.parametrize("names", [("vehicle.c1",), ("vehicle.c2",), ("vehicle.c1", "vehicle.c2")])
def test_tuned_damper_keeps_c2_below_c1_for_any_raw(names):
    p = fake("passive", names)
    assert {n: float(v) for n, v in zip(names, (tune.parameter_value(tune.apply(p, tune.initial_raw(p)), n) for n in names))} \
        == {n: float(tune.parameter_value((p.base_vehicle, None), n)) for n in names}            # the start at r = 0
    for r in (-60.0, -8.0, 3.0, 60.0):
        for i in range(len(names)):
            raw = {n: jnp.asarray(r if j == i else -r) for j, n in enumerate(names)}
            v, _ = tune.apply(p, raw)
            assert float(v.c2) <= float(v.c1) and float(v.c2) >= 0, (raw, float(v.c1), float(v.c2))
            v.validate()
    # a skyhook's model follows the plant's damper
    sky = fake("skyhook", ("vehicle.c1",))
    v, c = tune.apply(sky, {"vehicle.c1": jnp.asarray(-40.0)})
    assert float(c.model.c1) == float(v.c1) >= float(v.c2)


def test_tuned_parameters_are_validated_with_the_step_named():
    p = fake("passive", ("vehicle.c3",))
    tune.checked_apply(p, tune.initial_raw(p), 3)
    # c3 x e^12: the regularised damper's slope at rest is too stiff for dt
    with raises_naming(tune.TuningError, "step 7", "dt"):
        tune.checked_apply(p, {"vehicle.c3": jnp.asarray(12.0)}, 7)
