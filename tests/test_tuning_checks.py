"""Problems checked before anything is compiled: starts, weights, speeds, plant variants and sizes."""

import jax.numpy as jnp
import pytest

from jaxsusp import controllers, limits, tune
from jaxsusp.params import VehicleParams


def test_make_problem_rejects_starts_it_cannot_tune_before_compiling():
    sky = controllers.skyhook
    cases = [(("skyhook", ()), {}, "names is empty"),
             (("skyhook", ("c_sky", "c_sky")), {}, "named twice"),
             (("skyhook", ("c_sky",)), dict(controller=sky(-3000.0, u_max=3000.0)), "skyhook.c_sky = -3000"),
             (("skyhook", ("c_sky",)), dict(controller=sky(0.0)), "c_sky starts at 0; allowed: a start > 0"),
             (("skyhook", ("c_sky",)), dict(controller=sky(3000.0, u_max=-5.0)), "skyhook.u_max = -5"),
             (("lqr", ("w_tyre",)), dict(controller=controllers.lqr(tyre_defl=0.0)), "w_tyre starts at 0"),
             (("passive", ("vehicle.c1",)), dict(vehicle=VehicleParams.paper().replace(c1=jnp.asarray(350.0))),
              "vehicle.c1 = 350 starts at or below c2 = 350"),
             (("passive", ("vehicle.c2",)), dict(vehicle=VehicleParams.paper().replace(c2=jnp.asarray(0.0))),
              r"vehicle.c2 = 0 starts outside \(0, c1 = 1600\)"),
             # the article's car has no anti-roll bars: one is tuned from a start > 0 ([vehicle] arb_front)
             (("passive", ("vehicle.arb_front",)), {}, "vehicle.arb_front starts at 0; allowed: a start > 0"),
             (("skyhook", ("c_sky",)), dict(speeds=()), "speeds = "),
             (("skyhook", ("c_sky",)), dict(speeds=(15.0, 25.0), batch=1), "batch = 1 must be an integer >= 2"),
             (("skyhook", ("c_sky",)), dict(weights=tune.LossWeights(tyre_bound=1.5)), "tyre_bound = 1.5 is out of"),
             ]
    for args, kw, match in cases:
        with pytest.raises(ValueError, match=match):
            tune.make_problem(*args, **kw)
    # names=None is the family's first parameter (checked further, up to the speeds), () is refused
    with pytest.raises(ValueError, match="speeds = "):
        tune.make_problem("skyhook", None, speeds=())


@pytest.mark.parametrize("variants, kw, match", [
    ((("mass", (1.0,)),), {}, r"variants: 'mass' is not a VehicleParams leaf; allowed: m, mu"),
    ((("m", (1400.0, 1400.0)),), {}, r"variants: m: 1400\.0 is given twice"),
    ((("m", ()),), {}, r"variants: m has no values"),
    ((("m", (1400.0,)), ("m", (1500.0,))), {}, r"variants: 'm' is given twice; allowed: each field once"),
    ((("c1", (1000.0, 1200.0)),), dict(names=("c_sky", "vehicle.c1")), r"variants: 'c1' is also tuned"),
    ((("m", (1400.0, 1800.0)),), dict(batch=3), r"batch = 3 must be >= 4, the number of speeds x plant variants"),
    ((("m", (1400.0, -5.0)),), {}, r"variants: the plant \{'m': -5\.0\}: VehicleParams\.m = -5"),
])
def test_plant_variants_are_checked_before_compiling(variants, kw, match):
    names = kw.pop("names", ("c_sky",))
    with pytest.raises(ValueError, match=match):
        tune.make_problem("skyhook", names, speeds=(15.0, 25.0), batch=kw.pop("batch", 4), n_val=4,
                          variants=variants, **kw)


def test_library_sizes_are_refused_naming_the_parameter():
    for kw, name in ((dict(batch=10 ** 9), "batch"), (dict(n_val=10 ** 9), "n_val"), (dict(dt=1e-7), "dt"),
                     (dict(speeds=(200.0,)), "speeds")):
        with pytest.raises(limits.LimitError, match=name):
            tune.make_problem("skyhook", ("c_sky",), **dict(dict(duration=0.5, warmup=0.1, batch=2, n_val=2,
                                                                  speeds=(20.0,)), **kw))
