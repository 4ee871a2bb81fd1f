"""``jit`` for the library's compiled entry points, with XLA:CPU options chosen by precision.

jaxlib 0.10's CPU compiler hands reductions and small matrix products to YNNPACK. In float64 those
kernels are slower than XLA's own: the fuzzy system's reductions over its 25 rules took 22 us per
step as a YNN kernel against 1.7-1.8 us as an XLA loop fusion (profile of the PSMC tuning loss,
128 cars per device). Measured on 2 CPU cores, 256 roads x 10 s, interleaved in one process
(``benchmarks/RESULTS.md``, "Tried on 2026-12-16"): the PSMC tuning loss in float64 0.765 -> 0.567 s
with YNN off; the library before/after this module 0.570 -> 0.487 s, its gradient 2.91 -> 2.78 s;
the passive rollout unchanged. In float32 YNN is the faster one (the same loss 0.384 -> 0.533 s
without it), so float32 programs keep XLA's defaults.

The option is XLA's experimental ``xla_cpu_experimental_ynn_fusion_type``; where a jaxlib does not
know it, or on other backends, the defaults are used. Results agree to rounding (5e-16 relative).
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
    """``jax.jit(fun, **jit_kwargs)``, compiled with :data:`FLOAT64_CPU_OPTIONS` when an array
    argument is float64 (on CPU). Calls and ``.lower(...)`` dispatch on the arguments; called
    inside an outer trace it is plain ``jax.jit`` (inlined; the outer ``jit``'s options apply)."""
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
