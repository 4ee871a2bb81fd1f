"""The engine's choice for :func:`jaxsusp.simulate_metrics`: the native CPU kernel or XLA.

The kernel runs only the cases whose every leaf it declares it knows
(:func:`jaxsusp.native.unsupported`); ``engine="native"`` on any other case is an error naming why,
``"auto"`` runs it on XLA.
"""

from __future__ import annotations

import functools
import warnings
from typing import Any, NamedTuple

import jax

from .. import native
from ..controllers.base import Controller
from ..params import VehicleParams
from .checks import brief

__all__ = ["ENGINES", "native_engine", "NativeRoad"]

#: The values of ``simulate_metrics``' ``engine``.
ENGINES = ("auto", "xla", "native")


def native_engine(engine: str, params: VehicleParams, controller: Controller, dtype: Any, road: Any = None) -> bool:
    """Whether ``engine`` (checked) runs this problem on the native kernel.

    Args:
      engine: one of :data:`ENGINES`.
      params: the plant.
      controller: the controller.
      dtype: the run's float dtype.
      road: the road (samples or a :class:`~jaxsusp.road.ISO8608Stream`), or None.

    Returns:
      True for the native kernel, False for the XLA engine (with ``"auto"``, a ``RuntimeWarning``
      once where the problem suits the kernel but the kernel could not be built).

    Raises:
      ValueError: ``engine`` is not one of :data:`ENGINES`, or is ``"native"`` for a problem the
        kernel cannot run (the message says why).
    """
    if not isinstance(engine, str) or engine not in ENGINES:
        raise ValueError(f"engine = {brief(engine)}; allowed: one of {', '.join(map(repr, ENGINES))}")
    if engine == "xla":
        return False
    why = native.unsupported(params, controller, dtype, road)
    if why is None:
        return True
    if engine == "native":
        raise ValueError(f"engine = 'native' cannot run this problem: {why}; use engine='auto' or 'xla'")
    ok, build = native.available()
    if not ok and why == build:            # the problem suits the kernel, but there is none
        _warn_once(f"jaxsusp: simulate_metrics runs on the XLA engine: {why}")
    return False


@functools.cache
def _warn_once(message: str) -> None:
    warnings.warn(message, RuntimeWarning, stacklevel=3)


class NativeRoad(NamedTuple):
    """Road samples in the caller's layout (B, T, 4), for the native kernel (no transpose)."""

    q: jax.Array          #: (B, T, 4) road heights [m]
