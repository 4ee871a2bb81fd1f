"""The passive car: no actuator force."""

from __future__ import annotations

import jax.numpy as jnp

from .base import Controller, Observation

__all__ = ["Passive", "passive"]


class Passive(Controller):
    """``U_i = 0``: the car on its nonlinear springs and dampers alone."""

    name = "passive"

    def update(self, state, obs: Observation):
        """Zero force at every corner; the state is unchanged."""
        return jnp.zeros_like(obs.q), state


def passive() -> Passive:
    """The passive suspension (article's baseline).

    Returns:
      The controller (no parameters; its force is zero).
    """
    return Passive()
