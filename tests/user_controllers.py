"""A user's controller, as a recipe or sweep file names it: ``kind = "user_controllers:hybrid"``.

A hybrid skyhook-groundhook law with per-corner gains,
``U_i = -c_sky_i dz_i + c_gnd_i dzu_i``: ``dz_i`` the absolute vertical velocity of body corner i
(computed with the controller's own model of the car's geometry), ``dzu_i`` that of wheel i.
Written with the public interface only (the controller base class, the car model's functions).
"""

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp import VehicleParams
from jaxsusp.controllers import Controller, param
from jaxsusp.model import corner_heights


class Hybrid(Controller):
    """``U_i = -c_sky_i dz_i + c_gnd_i dzu_i``, saturated at ``u_max``."""

    c_sky: jax.Array = param(shape=(4,), doc="skyhook gain per corner [N s/m]")
    c_gnd: jax.Array = param(shape=(4,), doc="groundhook gain per corner [N s/m]")
    model: VehicleParams = param(None, doc="the controller's car (geometry a, b, l)")
    u_max: jax.Array | None = param(None, shape=(), doc="actuator force limit [N], None = unlimited")

    name = "hybrid"

    def update(self, state, obs):
        """The hybrid force at each corner; the state is unchanged."""
        dz = corner_heights(self.model, obs.x.body_rate)        # P @ body rates: corner velocities
        u = -self.c_sky * dz + self.c_gnd * obs.x.wheel_rate
        if self.u_max is not None:
            u = jnp.clip(u, -self.u_max, self.u_max)
        return u, state

    def validate(self):
        """Refuse negative or non-finite concrete gains; returns ``self``."""
        for name in ("c_sky", "c_gnd"):
            value = getattr(self, name)
            if not isinstance(value, jax.core.Tracer) and not np.all(np.isfinite(value) & (np.asarray(value) >= 0)):
                raise ValueError(f"hybrid.{name} = {np.asarray(value).tolist()} must be finite and >= 0")
        return self


def hybrid(car, c_sky=2000.0, c_gnd=500.0, u_max=None):
    """The hybrid controller for ``car``: each gain a number or four, one per corner [N s/m].

    Args:
      car: the car it is built for (its model).
      c_sky: skyhook gain(s).
      c_gnd: groundhook gain(s).
      u_max: force limit [N] (None: unlimited).

    Returns:
      The controller.
    """
    f = jnp.result_type(float)
    per_corner = lambda v: jnp.asarray(v, f) * jnp.ones(4, f)  # noqa: E731  (leading batch axes kept)
    return Hybrid(c_sky=per_corner(c_sky), c_gnd=per_corner(c_gnd), model=car,
                  u_max=None if u_max is None else jnp.asarray(u_max, f))


def not_a_controller(car):
    """A factory whose result is not a controller (for the error test)."""
    return {"car": car}
