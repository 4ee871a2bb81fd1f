"""Continuing a run: the engine's start at the last sample of an earlier :class:`~jaxsusp.simulate.Trajectory`."""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from .._tree import to_batch_last
from ..controllers.base import Controller, Observation
from ..model import CarState
from ..params import VehicleParams
from .preview import preview_of
from .trajectory import Trajectory

__all__ = ["continuation"]


def continuation(traj: Trajectory, controller: Controller, params: VehicleParams, batch: tuple[int, ...],
                 dtype: Any) -> dict:
    """The engine's start at the last sample of ``traj``, checked against this run.

    Args:
      traj: the trajectory to continue, batch shape ``batch``.
      controller: this run's controller, leaves batch last, not yet prepared.
      params: this run's plant, leaves batch last.
      batch: this run's batch shape.
      dtype: this run's float dtype.

    Returns:
      The keywords ``controller_state0``, ``force0`` (None for the ideal actuator) and ``t0`` [s] of
      :func:`~jaxsusp.engine.scan.rollout`, batch last.

    Raises:
      ValueError: ``traj`` has another batch shape or is of another kind of controller.
    """
    ref = jax.eval_shape(lambda c: c.prepare().init(_rest_observation(batch, dtype, preview_of(c))),
                         controller)   # traced only
    shape = tuple(traj.x.shape[:-2])
    if shape != tuple(batch):
        raise ValueError(f"continue_from has batch shape {shape} and this run {tuple(batch)}; allowed: the "
                         f"same batch (the same cars, roads and controllers)")
    if jax.tree_util.tree_structure(traj.controller_state) != jax.tree_util.tree_structure(ref):
        raise ValueError(f"continue_from's controller state is not the state {type(controller).__name__} keeps "
                         f"({jax.tree_util.tree_structure(traj.controller_state)}, where "
                         f"{type(controller).__name__}.init gives {jax.tree_util.tree_structure(ref)}); allowed: a "
                         f"trajectory of a {type(controller).__name__} controller")
    nds = jax.tree_util.tree_map(lambda a: jnp.ndim(a) - len(batch), traj.controller_state)
    same_kind = lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a  # noqa: E731
    cstate = to_batch_last(jax.tree_util.tree_map(same_kind, traj.controller_state), nds, batch)
    force = to_batch_last(jnp.asarray(traj.u[..., -1, :], dtype), 1, batch) if params.actuator_tau is not None else None
    return dict(controller_state0=cstate, force0=force, t0=jnp.asarray(traj.t[-1], dtype))


def _rest_observation(batch, dtype, preview):
    size = int(math.prod(batch))
    coming = None if preview is None else jnp.zeros((preview.samples, 4, size), dtype)
    return Observation(jnp.zeros((), dtype), CarState.zeros((size,), dtype), jnp.zeros((4, size), dtype), 1e-3,
                       coming)
