"""The tuning problem's road cells: speeds and plant variants in blocks as even as possible."""

import numpy as np

from jaxsusp import tune
from tuning_helpers import fake


def test_roads_split_over_speeds_as_evenly_as_possible():
    assert list(tune.road_speeds((15.0, 25.0), 4)) == [15.0, 15.0, 25.0, 25.0]       # multiples: as before
    assert list(tune.road_speeds((15.0, 25.0), 5)) == [15.0, 15.0, 15.0, 25.0, 25.0]
    assert list(tune.road_speeds((10.0, 20.0, 30.0), 4)) == [10.0, 10.0, 20.0, 30.0]  # every speed gets a road
    assert list(tune.road_speeds((20.0,), 3)) == [20.0] * 3


def test_roads_split_over_speeds_and_plant_variants_in_equal_blocks():
    p = fake("skyhook", ("c_sky",), speeds=(15.0, 25.0), batch=8, n_val=8,
             variants=(("m", (1400.0, 1800.0)), ("actuator_tau", (0.0, 0.01))))
    assert tune.variant_cells(p) == [dict(m=1400.0, actuator_tau=0.0), dict(m=1400.0, actuator_tau=0.01),
                                     dict(m=1800.0, actuator_tau=0.0), dict(m=1800.0, actuator_tau=0.01)]
    speeds, variant = tune.road_cells(p, 16)
    assert list(speeds) == [15.0] * 8 + [25.0] * 8 and list(variant) == [0, 0, 1, 1, 2, 2, 3, 3] * 2
    car = tune.plant(p, p.base_vehicle, 16)
    assert list(np.asarray(car.m)) == [1400.0] * 4 + [1800.0] * 4 + [1400.0] * 4 + [1800.0] * 4
    assert list(np.asarray(car.actuator_tau)) == [0.0, 0.0, 0.01, 0.01] * 4
    assert float(car.ks) == float(p.base_vehicle.ks)                    # the other leaves stay the car's
    q = fake("skyhook", ("c_sky",), speeds=(15.0, 25.0))                 # no variants: road_speeds, the car itself
    assert tune.variant_cells(q) == [{}] and list(tune.road_cells(q, 5)[0]) == list(tune.road_speeds((15.0, 25.0), 5))
    assert tune.plant(q, q.base_vehicle, 5) is q.base_vehicle
