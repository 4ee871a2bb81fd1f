"""A user's own controller, outside the package: a hybrid skyhook-groundhook law with per-corner gains.

``U_i = -c_sky_i dz_i + c_gnd_i dzu_i``, saturated at ``u_max``: ``dz_i`` the absolute vertical velocity of
body corner i (from the controller's own model of the car's geometry), ``dzu_i`` that of wheel i. The actuator
force ``U_i`` pushes the body up and the wheel down, so ``-c_sky_i dz_i`` is a damper from the body to the sky
and ``+c_gnd_i dzu_i`` one from the wheel to the ground (the force on the wheel is ``-c_gnd_i dzu_i``).

Recipes name the factory by its import path, ``kind = "hybrid_hook:hybrid"`` (``hybrid_hook_tune.toml``,
``hybrid_hook_sweep.toml``, next to this file). Written with public names only.
"""

import jax
import jax.numpy as jnp

from jaxsusp import VehicleParams
from jaxsusp.controllers import Controller, param
from jaxsusp.model import corner_heights


class HybridHook(Controller):
    """Skyhook on the body corners, groundhook on the wheels, one gain of each per corner."""

    model: VehicleParams = param(doc="the controller's nominal car (its geometry a, b, l)")
    c_sky: jax.Array = param(shape=(4,), doc="skyhook damping per corner [N s/m] (FL, FR, RL, RR)")
    c_gnd: jax.Array = param(shape=(4,), doc="groundhook damping per corner [N s/m]")
    u_max: jax.Array | None = param(None, shape=(), doc="actuator force limit [N], None = unlimited")
    name = "hybrid-hook"                                             # its name in tables and plots

    def update(self, state, obs):
        """The four forces (4, B) [N]; no state of its own."""
        dz = corner_heights(self.model, obs.x.body_rate)            # body corner velocities (4, B)
        u = -self.c_sky * dz + self.c_gnd * obs.x.wheel_rate
        if self.u_max is not None:
            u = jnp.clip(u, -self.u_max, self.u_max)
        return u, state


def hybrid(car, c_sky=2500.0, c_gnd=300.0, u_max=3000.0):
    """The hybrid controller for ``car``: each gain a number or four (one per corner) [N s/m]; ``u_max`` [N] or None."""
    corners = lambda v: jnp.asarray(v, float) * jnp.ones(4)          # noqa: E731  (leading batch axes kept)
    return HybridHook(model=car, c_sky=corners(c_sky), c_gnd=corners(c_gnd),
                      u_max=None if u_max is None else jnp.asarray(u_max, float))
