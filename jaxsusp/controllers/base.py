"""The controller interface: a parameter pytree with two pure methods, in the style of optax.

A controller is an immutable :func:`~jaxsusp._tree.pytree_dataclass` whose array fields are its
tunable numbers (every one a leaf, so ``jax.grad`` and ``jax.vmap`` reach it) and whose static
fields are configuration. The rollout calls, once per control period::

    state = controller.init(obs0)               # before the first step
    u, state = controller.update(state, obs)    # force held over the control period (ZOH)

Both are pure functions of their arguments. Arrays in the observation and in the state are
batch-last: physical axes first, one trailing batch axis (size 1 for a single car). A controller
knows the car only through its own fields (e.g. a nominal :class:`~jaxsusp.VehicleParams`) and
the functions of :mod:`jaxsusp.model`; it never sees the plant's parameters.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..model import CarState

__all__ = ["Observation", "Controller", "check_positive"]


class Observation(NamedTuple):
    """What a controller measures at a control instant (full state feedback, as in the article).

    Attributes:
      t: time [s], a scalar.
      x: the car's state blocks (each with a trailing batch axis).
      q: road heights under the four wheels [m], shape (4, B).
    """

    t: jax.Array
    x: CarState
    q: jax.Array


class Controller:
    """Base class; subclasses are ``@pytree_dataclass`` classes that override the methods."""

    #: display name used in tables and plots
    name: str = "controller"

    def init(self, obs: Observation) -> Any:
        """Initial controller state (a pytree, possibly empty)."""
        return ()

    def update(self, state, obs: Observation):
        """Return ``(u, state)``: actuator forces U_i [N], shape (4, B), and the next state."""
        raise NotImplementedError

    def validate(self) -> "Controller":
        """Raise ``ValueError`` naming any out-of-range concrete parameter; return ``self``."""
        return self


def check_positive(owner: str, name: str, value, allow_zero: bool = False, allow_none: bool = False):
    """Raise ``ValueError`` if a concrete ``value`` is not > 0 (or >= 0)."""
    import numpy as np

    if value is None:
        if allow_none:
            return
        raise ValueError(f"{owner}.{name} is required")
    if isinstance(value, jax.core.Tracer):
        return
    v = np.asarray(value)
    bad = ~np.isfinite(v) | ((v < 0) if allow_zero else (v <= 0))
    if np.any(bad):
        rng = ">= 0" if allow_zero else "> 0"
        shown = f"{float(v.reshape(-1)[np.argmax(bad.reshape(-1))]):g}"
        raise ValueError(f"{owner}.{name} = {shown} is out of range; allowed: finite and {rng}")
