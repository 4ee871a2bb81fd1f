"""The engine tests' shared problems: the paper's car, the passive controller, a short flat road and
two test roads (a bump under the left wheels, a smooth random road)."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxsusp as js

CAR = js.VehicleParams.paper()
PASSIVE = js.controllers.passive()
Q11 = jnp.zeros((11, 4))


def bump_left(T, dt, height=0.05, length=0.5, speed=10.0, start=1.0, wheelbase=3.1, both=False):
    """Raised-cosine bump under the left wheels (rear meets it wheelbase/speed later)."""
    t = np.arange(T) * dt
    q = np.zeros((T, 4))
    for col, delay in ((0, 0.0), (2, wheelbase / speed)):
        s = speed * (t - delay) - start
        inside = (s >= 0) & (s <= length)
        q[:, col] = np.where(inside, 0.5 * height * (1 - np.cos(2 * np.pi * s / length)), 0.0)
    if both:
        q[:, 1], q[:, 3] = q[:, 0], q[:, 2]
    return q


def rough(key, T, scale=0.005):
    """A smooth-ish random road (not ISO; just input for engine tests)."""
    w = jax.random.normal(key, (T, 4))
    return scale * jnp.cumsum(w, 0) / jnp.sqrt(T)
