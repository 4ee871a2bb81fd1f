"""Skyhook control, in its add-on and ideal forms."""

from __future__ import annotations

import jax

from .._math import matvec, saturate
from ..model import car_matrices
from ..params import VehicleParams
from .base import Controller, Observation, check_flag, check_model, check_positive, real_array, param, static

__all__ = ["Skyhook", "skyhook"]


class Skyhook(Controller):
    """Skyhook damping of the four body corners.

    * add-on (``ideal=False``): ``U_i = -c_sky dz_i``, on top of the full passive damper;
    * ideal (``ideal=True``): ``U_i = c1 v_i - c_sky dz_i``: the actuator also cancels the passive
      damper's linear term, as when the damper itself is the skyhook damper,

    with ``dz_i`` the absolute vertical velocity of body corner i and ``v_i = dz_i - dzu_i`` the
    suspension's deflection rate. The controller computes both from the measured state with its own
    model of the car (geometry a, b, l and damping c1), by default the article's.
    """

    c_sky: jax.Array = param(shape=(), doc="skyhook damping c_sky [N s/m]")
    u_max: jax.Array | None = param(None, shape=(), doc="actuator force limit [N], None = unlimited")
    model: VehicleParams = param(None, doc="the controller's nominal car (geometry, c1)")
    ideal: bool = static(False, doc="cancel the passive damper's linear term")

    @property
    def name(self):
        return "skyhook-ideal" if self.ideal else "skyhook"

    def update(self, state, obs: Observation):
        """The sky-hook force at each corner (plus ``c1 v_i`` in the ideal form), saturated."""
        mats = car_matrices(self.model)
        dz = matvec(mats.P, obs.x.body_rate)              # absolute corner velocities
        u = -self.c_sky * dz
        if self.ideal:
            u = u + self.model.c1 * (dz - obs.x.wheel_rate)   # cancel c1 * v_i
        return saturate(u, self.u_max), state

    def validate(self):
        """Check the concrete parameters; returns ``self`` (see :meth:`Controller.validate`)."""
        check_flag("skyhook", "ideal", self.ideal)
        check_model("skyhook", self.model)
        check_positive("skyhook", "c_sky", self.c_sky, allow_zero=True)
        check_positive("skyhook", "u_max", self.u_max, allow_none=True)
        self.model.validate()
        return self


def skyhook(c_sky=3000.0, ideal: bool = False, u_max=None, model: VehicleParams | None = None) -> Skyhook:
    """Skyhook controller with damping ``c_sky`` [N s/m] (see :class:`Skyhook`).

    Args:
      c_sky: skyhook damping [N s/m] (a leaf: differentiable, batchable).
      ideal: False for the add-on form, True for the ideal form that cancels c1.
      u_max: optional actuator force limit [N].
      model: the controller's car; default :meth:`VehicleParams.paper`.

    Returns:
      The controller.

    Raises:
      TypeError: a non-real ``c_sky`` or ``u_max``, a non-bool ``ideal``, or a ``model`` that is
        not a ``VehicleParams``.
    """
    model = VehicleParams.paper() if model is None else check_model("skyhook", model)
    c_sky = real_array("skyhook", "c_sky", c_sky)
    u_max = None if u_max is None else real_array("skyhook", "u_max", u_max)
    return Skyhook(c_sky=c_sky, u_max=u_max, model=model, ideal=check_flag("skyhook", "ideal", ideal))
