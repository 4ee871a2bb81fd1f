"""Derivatives of a native function: reverse mode by the kernel's own adjoint, forward mode by the XLA
engine's JVP (:func:`with_derivatives`)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero, linear_call

__all__ = ["with_derivatives", "linear_call_batches"]


@functools.cache
def linear_call_batches() -> bool:
    """Give ``linear_call`` a batching rule (JAX has none), once; whether it has one.

    Forward mode batched over tangents (``jax.jacfwd``, ``vmap`` of ``jvp``) binds the tangent's
    ``linear_call`` under ``vmap``: the rule evaluates its callee, the XLA engine's JVP, batched. (Its
    custom transpose is not kept under ``vmap``: reverse mode of a batched forward mode, which no
    caller does, would transpose the XLA JVP.) No public mechanism does this: a
    ``jax.custom_batching.custom_vmap`` around the ``linear_call`` (or a ``jax.custom_vjp`` in its place)
    has no transpose rule, so reverse mode fails. The rule is registered the way a custom primitive's
    is, through ``jax.interpreters.batching``, on the primitive that a traced ``linear_call`` binds;
    False where either is not as expected, and then the native adjoint is not used at all
    (:func:`with_derivatives`).

    Returns:
      Whether ``linear_call`` can be batched.
    """
    try:             # imported here: a JAX without them falls back instead of failing to import
        from jax.extend.core import jaxpr_as_fun
        from jax.interpreters import batching

        probe = jax.make_jaxpr(lambda t: linear_call(lambda _, t: t, lambda _, c: c, (), t))(1.0)
        prim = probe.eqns[0].primitive

        def rule(args, dims, **params):
            axes = [d if isinstance(d, int) else None for d in dims]     # not mapped: None or a marker
            out = jax.vmap(jaxpr_as_fun(params["callee"]), in_axes=axes)(*args)
            return out, [0] * len(out)

        batching.primitive_batchers[prim] = rule
        # the rule as JAX calls it, on concrete values even where the first caller is being traced
        with jax.ensure_compile_time_eval():
            batched = jax.vmap(lambda t: linear_call(lambda _, t: 2 * t, lambda _, c: 2 * c, (), t))(np.ones(2))
        return bool(np.all(np.asarray(batched) == 2))
    except Exception:  # noqa: BLE001 -- another JAX: the XLA engine's derivatives only
        return False


def with_derivatives(native_fn, adjoint_fn, xla_fn, drawn=lambda road: road):
    """A function with the values of ``native_fn``, reverse mode by ``adjoint_fn`` and forward mode by ``xla_fn``.

    A :func:`jax.custom_jvp` whose tangent is a :func:`jax.custom_derivatives.linear_call`: forward mode
    evaluates its callee, the XLA engine's JVP; reverse mode transposes it, which is the kernel's
    adjoint, so ``jax.grad`` never runs the XLA engine. The XLA engine's derivatives are used whole
    (its ``jax.jvp`` for the tangent, JAX's transpose of it for reverse mode) where the adjoint does not
    apply: ``adjoint_fn`` None or a differentiated road. Forward mode batched over tangents
    (``jax.jacfwd``, ``vmap`` of ``jvp``) evaluates the callee batched
    (:func:`linear_call_batches`).

    Args:
      native_fn: ``native_fn(params, controller, road, x0)``, the values (the kernel).
      adjoint_fn: the same function on the kernel with its own adjoint
        (``rollout_statistics(adjoint=True)``), or None: reverse mode by the XLA engine too.
      xla_fn: the same function on the XLA engine.
      drawn: ``drawn(road)``, the road as the kernel drives on it, for the XLA engine's JVP (a stream's
        samples as the kernel draws them, :func:`~jaxsusp.native.road_samples`), so that forward and
        reverse mode differentiate the same values.

    Returns:
      ``fn(params, controller, road, x0)``, differentiable in every argument.
    """
    fn = jax.custom_jvp(native_fn)
    batches = linear_call_batches()
    is_zero = lambda t: isinstance(t, SymbolicZero)  # noqa: E731

    def zeros(t, p):
        if not is_zero(t):
            return t
        dtype = jnp.result_type(p)
        if jnp.issubdtype(dtype, jnp.inexact):
            return jnp.zeros(jnp.shape(p), dtype)
        return np.zeros(jnp.shape(p), jax.dtypes.float0)

    def rule(primals, tangents):
        params, controller, road, x0 = primals
        dense = jax.tree_util.tree_map(zeros, tangents, primals, is_leaf=is_zero)
        road_fixed = all(is_zero(t) for t in jax.tree_util.tree_leaves(tangents[2], is_leaf=is_zero))
        if adjoint_fn is not None and road_fixed and batches:
            others = (params, controller, x0)
            out, vjp = jax.vjp(lambda p, c, x: adjoint_fn(p, c, road, x), *others)
            # the perturbed leaves only are linear_call's operands (its transpose needs each of them
            # to be a tangent); the others are zero
            t_leaves, tdef = jax.tree_util.tree_flatten((tangents[0], tangents[1], tangents[3]), is_leaf=is_zero)
            d_leaves = jax.tree_util.tree_leaves((dense[0], dense[1], dense[3]))
            live = [i for i, t in enumerate(t_leaves) if not is_zero(t)]

            def forward(res, lin):
                full = list(d_leaves)
                for i, t in zip(live, lin):
                    full[i] = t
                q = drawn(road)          # the road the kernel drives on: both modes differentiate it
                return jax.jvp(lambda p, c, x: xla_fn(p, c, q, x), res[0], tuple(tdef.unflatten(full)))[1]

            def transpose(res, ct):
                cts = jax.tree_util.tree_leaves(res[1](ct))
                return [cts[i] for i in live]

            return out, linear_call(forward, transpose, (others, vjp), [t_leaves[i] for i in live])
        return jax.jvp(xla_fn, primals, dense)

    fn.defjvp(rule, symbolic_zeros=True)
    return fn
