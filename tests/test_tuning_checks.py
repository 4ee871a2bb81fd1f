"""Problems checked before anything is compiled: starts, weights, speeds, plant variants and sizes."""

import jax.numpy as jnp
import pytest

from jaxsusp import controllers, limits, tune
from jaxsusp.params import VehicleParams
from errors import raises_naming


def test_make_problem_rejects_starts_it_cannot_tune_before_compiling():
    sky = controllers.skyhook
    cases = [(("skyhook", ()), {}, ("names",)),
             (("skyhook", ("c_sky", "c_sky")), {}, ("names", "'c_sky'")),
             (("skyhook", ("c_sky",)), dict(controller=sky(-3000.0, u_max=3000.0)), ("skyhook.c_sky", "-3000")),
             (("skyhook", ("c_sky",)), dict(controller=sky(0.0)), ("c_sky", "0")),
             (("skyhook", ("c_sky",)), dict(controller=sky(3000.0, u_max=-5.0)), ("skyhook.u_max", "-5")),
             (("lqr", ("w_tyre",)), dict(controller=controllers.lqr(tyre_defl=0.0)), ("w_tyre", "0")),
             (("passive", ("vehicle.c1",)), dict(vehicle=VehicleParams.paper().replace(c1=jnp.asarray(350.0))),
              ("vehicle.c1", "350", "c2")),
             (("passive", ("vehicle.c2",)), dict(vehicle=VehicleParams.paper().replace(c2=jnp.asarray(0.0))),
              ("vehicle.c2", "0", "c1 = 1600")),                       # the range's upper bound: c1
             # the article's car has no anti-roll bars: one is tuned from a start > 0 ([vehicle] arb_front)
             (("passive", ("vehicle.arb_front",)), {}, ("vehicle.arb_front", "0")),
             (("skyhook", ("c_sky",)), dict(speeds=()), ("speeds",)),
             (("skyhook", ("c_sky",)), dict(speeds=(15.0, 25.0), batch=1), ("batch", "1")),
             (("skyhook", ("c_sky",)), dict(weights=tune.LossWeights(tyre_bound=1.5)), ("LossWeights.tyre_bound", "1.5")),
             ]
    for args, kw, names in cases:
        with raises_naming(ValueError, *names):
            tune.make_problem(*args, **kw)
    # names=None is the family's first parameter (checked further, up to the speeds), () is refused
    with raises_naming(ValueError, "speeds"):
        tune.make_problem("skyhook", None, speeds=())


@pytest.mark.parametrize("variants, kw, expected", [
    ((("mass", (1.0,)),), {}, ("variants", "'mass'")),
    ((("m", (1400.0, 1400.0)),), {}, ("variants", "m", "1400.0")),
    ((("m", ()),), {}, ("variants", "m")),
    ((("m", (1400.0,)), ("m", (1500.0,))), {}, ("variants", "'m'")),
    ((("c1", (1000.0, 1200.0)),), dict(names=("c_sky", "vehicle.c1")), ("variants", "'c1'", "vehicle.c1")),
    ((("m", (1400.0, 1800.0)),), dict(batch=3), ("batch", "3", "4")),      # the bound: speeds x variants
    ((("m", (1400.0, -5.0)),), {}, ("variants", "{'m': -5.0}", "VehicleParams.m", "-5")),
])
def test_plant_variants_are_checked_before_compiling(variants, kw, expected):
    names = kw.pop("names", ("c_sky",))
    with raises_naming(ValueError, *expected):
        tune.make_problem("skyhook", names, speeds=(15.0, 25.0), batch=kw.pop("batch", 4), n_val=4,
                          variants=variants, **kw)


def test_library_sizes_are_refused_naming_the_parameter():
    for kw, name in ((dict(batch=10 ** 9), "batch"), (dict(n_val=10 ** 9), "n_val"), (dict(dt=1e-7), "dt"),
                     (dict(speeds=(200.0,)), "speeds")):
        with pytest.raises(limits.LimitError, match=name):
            tune.make_problem("skyhook", ("c_sky",), **dict(dict(duration=0.5, warmup=0.1, batch=2, n_val=2,
                                                                  speeds=(20.0,)), **kw))
