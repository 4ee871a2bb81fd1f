"""Problems and comparisons shared by the native kernel's tests (tests/test_native_*.py): the car, the
roads, the controllers, and the native-against-XLA comparison."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import native
from jaxsusp.config import ISO8608_CLASSES

#: the skip of a test module that needs the kernel (no compiler: the reason)
NEEDS_KERNEL = pytest.mark.skipif(not native.available()[0], reason=f"native kernel: {native.available()[1]}")

DT = 1e-3
CAR = js.VehicleParams.paper()
#: the article's car with front and rear anti-roll bars (different) [N m/rad]
BARS = CAR.replace(arb_front=jnp.asarray(20000.0), arb_rear=jnp.asarray(8000.0))
PASSIVE = js.controllers.passive()


#: the most roads and seconds :func:`roads` gives
ROADS_MAX, SECONDS_MAX = 200, 1.0


@functools.lru_cache(maxsize=None)
def _road_set(seed):
    """ROADS_MAX roads of SECONDS_MAX s at 20 m/s, class C, float64 (host memory): generated once per
    process and seed (one compiled generator for every shape the tests ask for)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), ROADS_MAX)
    return np.asarray(jax.vmap(lambda k: js.road.iso8608(k, "C", 20.0, SECONDS_MAX, DT))(keys))


def roads(n, seconds=1.0, seed=0, road_class="D", dtype=jnp.float64):
    """n ISO 8608 roads (n, T, 4) at 20 m/s; the suite runs with float64 enabled (conftest). The first
    n roads and T samples of one set (a road's start is a road of that class), scaled from class C
    to ``road_class`` by the square root of the ratio of the classes' Gd(n0) (the heights' spectrum
    is proportional to Gd(n0))."""
    steps = int(round(seconds / DT)) + 1
    if n > ROADS_MAX or steps > int(round(SECONDS_MAX / DT)) + 1:
        raise ValueError(f"roads: at most {ROADS_MAX} roads of {SECONDS_MAX} s")
    scale = np.sqrt(ISO8608_CLASSES[road_class] / ISO8608_CLASSES["C"])
    return jnp.asarray(scale * _road_set(seed)[:n, :steps], dtype)


def both(q, car=CAR, controller=PASSIVE, **kw):
    return (js.simulate_metrics(car, controller, q, DT, engine="xla", **kw),
            js.simulate_metrics(car, controller, q, DT, engine="native", **kw))


def assert_close(a, b, rtol, atol=0.0):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(np.asarray(b[k]), np.asarray(a[k]), rtol=rtol, atol=atol, err_msg=k)


def custom_memberships():
    """Three memberships per input at uneven centres and widths (the kernel's n_mf is not fixed at 5)."""
    from jaxsusp.controllers.psmc import DEFAULT_SPANS

    spans = np.asarray(DEFAULT_SPANS)[..., None]
    centres = spans * np.asarray([-0.8, 0.1, 1.2])
    widths = spans * np.asarray([0.5, 0.9, 0.7])
    return dict(centres=jnp.asarray(centres), widths=jnp.asarray(widths))


CONTROLLERS = {
    "skyhook": lambda: js.controllers.skyhook(4000.0, u_max=800.0),
    "skyhook-ideal": lambda: js.controllers.skyhook(2500.0, ideal=True),
    "lqr": lambda: js.controllers.lqr(CAR),
    "psmc": lambda: js.controllers.psmc(CAR),
    "psmc-sign-zero-groundhook": lambda: js.controllers.psmc(CAR, robust="sign", reference="zero", groundhook=800.0,
                                                             u_max=None, **custom_memberships()),
    # the projection onto |w| <= M0 from the first steps on, and from part way (the kernel skips the
    # weights' norm while its bound of them stays below M0)
    "psmc-projected": lambda: js.controllers.psmc(CAR, M0=0.05, rate=50.0, u_max=800.0),
    "psmc-projected-later": lambda: js.controllers.psmc(CAR, M0=0.012, rate=8.0, u_max=800.0),
}


def every_metric(m):
    """One scalar of every floating metric, each with its own weight: each statistic's adjoint counts."""
    names = [k for k in sorted(m) if jnp.issubdtype(m[k].dtype, jnp.floating)]
    return sum((0.3 + 0.1 * i) * jnp.mean(m[k]) for i, k in enumerate(names))
