"""The batch-last layout and the device sharding: inputs to the engine's layout, results back.

Users give leading batch axes; the engine runs ``state (14, B)`` with every batched leaf's batch
axis last. :func:`batch_setup` converts the inputs, :func:`batch_sharded` splits a batch-last
program over the local devices, and :func:`gather` assembles the results in the caller's batch
shape.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._tree import batch_shape_of, event_ndims, from_batch_last, to_batch_last, tree_cast
from ..controllers.base import Controller
from ..model import CarState
from ..params import VehicleParams

__all__ = ["batch_setup", "batch_sharded", "gather", "time_major", "prepare_controller"]


def batch_setup(params: VehicleParams, controller: Controller, q: jax.Array, x0: jax.Array | None,
                road: bool = True) -> tuple:
    """The batch shape and the batch-last versions of every input.

    Args:
      params: the plant, leaves with leading batch axes or none (cast to ``q``'s dtype).
      controller: the controller, leaves like ``params``' (cast to ``q``'s dtype).
      q: road samples (..., T, 4) [m]; their dtype is the run's.
      x0: initial states (..., 14), or None (rest).
      road: return the road batch-last; with False it is returned as None where it already has the
        whole batch shape (the native kernel reads it as it is), batch-last otherwise.

    Returns:
      ``(batch, params, controller, q, x0)``: the broadcast batch shape, the parameters with
      batch-last leaves, the road (T, 4, B or 1) (or None, see ``road``) and the initial state
      (:class:`~jaxsusp.model.CarState`, blocks (n, B)), B the batch's size.

    Raises:
      ValueError: the inputs' batch shapes do not broadcast.
    """
    dtype = q.dtype
    params = tree_cast(params, dtype)
    controller = tree_cast(controller, dtype)
    nd_p, nd_c = event_ndims(params), event_ndims(controller)
    batch = batch_shape_of((params, nd_p), (controller, nd_c), (q, 2),
                           *([(x0, 1)] if x0 is not None else []),
                           names=("params", "controller", "q", "x0"))
    size = int(math.prod(batch))
    params_bl = to_batch_last(params, nd_p, batch)
    ctrl_bl = to_batch_last(controller, nd_c, batch)
    q_bl = to_batch_last(q, 2, batch) if road or tuple(q.shape[:-2]) != tuple(batch) else None  # (T, 4, B or 1)
    if x0 is None:
        x0_bl = CarState.zeros((size,), dtype)
    else:
        x0_bl = to_batch_last(jnp.asarray(x0, dtype), 1, batch)
        x0_bl = CarState.from_vector(jnp.broadcast_to(x0_bl, (14, size)))
    return batch, params_bl, ctrl_bl, q_bl, x0_bl


@jax.jit
def prepare_controller(controller: Controller) -> Controller:
    """The controller's design step (``controller.prepare()``), compiled on its own.

    Its linear algebra (LAPACK solves of the Riccati iteration) must not run inside the
    multi-device program, where batched solves on forced host CPU devices were seen to deadlock.

    Args:
      controller: the controller, leaves batch last.

    Returns:
      The prepared controller.
    """
    return controller.prepare()


def gather(a: Any, batch: tuple[int, ...]) -> jax.Array:
    """A batch-last output (n..., B) -> (*batch, n...).

    Concrete (sharded) results are assembled on the host from their shards, never by an XLA
    collective: on forced host CPU devices a collective that waits behind a long rollout on another
    device can hit XLA's rendezvous timeout.

    Args:
      a: the output, its last axis the batch (B or 1, which broadcasts).
      batch: the batch shape, of size B.

    Returns:
      The output with the batch axes in front.
    """
    if isinstance(a, jax.core.Tracer):
        return from_batch_last(a, batch)
    a = np.asarray(jax.device_get(a))  # (n..., B) in host memory
    a = np.broadcast_to(a, a.shape[:-1] + (int(math.prod(batch)),))
    return jnp.asarray(np.moveaxis(a, -1, 0).reshape(tuple(batch) + a.shape[:-1]))


def time_major(a: Any, batch: tuple[int, ...]) -> jax.Array:
    """A batch-last history (N, n, B) -> (*batch, N, n), assembled like :func:`gather`.

    Args:
      a: the history, time first and the batch last.
      batch: the batch shape, of size B.

    Returns:
      The history with the batch axes in front.
    """
    return gather(a, batch)


def batch_sharded(fn: Callable, size: int, *args: Any) -> Any:
    """Run ``fn(*args)`` with every batch-last array split over the local devices.

    Arrays whose trailing axis has length ``size`` (> 1) are sharded on it, everything else is
    replicated; each device runs ``fn`` on its share (``shard_map``), so no communication happens
    inside the rollout. A parameter field that holds exactly its event rank (a design matrix
    that ``prepare()`` computed once for every car, e.g. PSMC's (3, 4) attitude map or LQR's
    (4, 14) gain) has no batch axis, whatever its last dimension: it is replicated (sharding it
    when that dimension happened to equal the batch once split a (3, 4) matrix in two, for PSMC on
    4 roads). With one device, or a batch that does not divide evenly, this is just
    ``fn(*args)``; the results are identical either way.

    Args:
      fn: the batch-last program, ``fn(*args)``; its outputs' batch axes last too.
      size: the batch's size B.
      *args: ``fn``'s arguments (pytrees).

    Returns:
      ``fn(*args)``.
    """
    devices = jax.local_devices()   # a multi-host run shards each process's own batch locally
    n_dev = len(devices)
    if n_dev == 1 or size % n_dev or size == 1:
        return fn(*args)
    from jax.sharding import Mesh, PartitionSpec as P

    mesh = Mesh(np.asarray(devices), ("batch",))

    def spec(a, event_ndim=0):
        shape = np.shape(a)
        if len(shape) > event_ndim and shape[-1] == size:   # a batch axis beyond the event axes
            return P(*([None] * (len(shape) - 1)), "batch")
        return P()

    in_specs = jax.tree_util.tree_map(spec, args, event_ndims(args))
    out_shapes = jax.eval_shape(fn, *args)
    out_specs = jax.tree_util.tree_map(spec, out_shapes)
    # check_vma=False: zero-initialised carries (metric accumulators) are per-device by design
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)(*args)
