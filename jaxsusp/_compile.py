"""``jit`` for the library's compiled entry points, with XLA:CPU options chosen by precision.

jaxlib 0.10's CPU compiler hands reductions and small matrix products to YNNPACK. In float64 those
kernels are slower than XLA's own loop fusions (most visibly the fuzzy system's reductions over its
25 rules in the PSMC tuning loss), so float64 programs turn YNN off; in float32 YNN is the faster
one, so float32 programs keep XLA's defaults.

The option is XLA's experimental ``xla_cpu_experimental_ynn_fusion_type``; where a jaxlib does not
know it, or on other backends, the defaults are used. Results agree to rounding.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

__all__ = ["jit"]

#: the float64 options: no YNN fusions (empty list of fusion types)
FLOAT64_CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


@functools.cache
def _float64_options() -> dict | None:
    """:data:`FLOAT64_CPU_OPTIONS` where the backend is CPU and XLA accepts them, else None."""
    try:
        if jax.default_backend() != "cpu":
            return None
        jax.jit(lambda x: x + 1, compiler_options=FLOAT64_CPU_OPTIONS).lower(np.float64(1.0)).compile()
    except Exception:             # noqa: BLE001 -- unknown option in this jaxlib: keep the defaults
        return None
    return FLOAT64_CPU_OPTIONS


def _wants_float64_options(tree) -> bool:
    """Float64 arrays among the arguments, and none traced: XLA takes compiler options only
    for a top-level ``jit`` (inside an outer trace the function is inlined into that program)."""
    leaves = jax.tree_util.tree_leaves(tree)
    if any(isinstance(leaf, jax.core.Tracer) for leaf in leaves):
        return False
    return any(getattr(leaf, "dtype", None) == np.float64 for leaf in leaves)


def jit(fun, **jit_kwargs):
    """``jax.jit(fun, **jit_kwargs)``, compiled with :data:`FLOAT64_CPU_OPTIONS` for float64 on CPU.

    Calls and ``.lower(...)`` dispatch on the arguments: the options apply when an array argument
    is float64; called inside an outer trace it is plain ``jax.jit`` (inlined; the outer ``jit``'s
    options apply).

    Args:
      fun: the function to compile.
      **jit_kwargs: passed to ``jax.jit`` (``static_argnames``, ``donate_argnums``, ...).

    Returns:
      The jitted function, with a ``lower`` method.
    """
    default = jax.jit(fun, **jit_kwargs)

    @functools.cache
    def float64_version():
        options = _float64_options()
        return default if options is None else jax.jit(fun, compiler_options=options, **jit_kwargs)

    def pick(args, kwargs):
        return float64_version() if _wants_float64_options((args, kwargs)) else default

    @functools.wraps(fun)
    def wrapped(*args, **kwargs):
        return pick(args, kwargs)(*args, **kwargs)

    wrapped.lower = lambda *args, **kwargs: pick(args, kwargs).lower(*args, **kwargs)
    return wrapped
