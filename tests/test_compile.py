"""The library's jit (jaxsusp._compile): XLA:CPU options by dtype."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest


def test_library_jit_compiles_float64_without_ynn_fusions_and_float32_with_xla_defaults():
    """``jaxsusp._compile.jit``: float64 arguments get the CPU options (no YNNPACK fusions, which
    are slow in float64), float32 ones XLA's defaults; both give the same numbers to rounding."""
    import re

    from jaxsusp import _compile

    def f(w, mu):
        return jnp.sum(w * mu, axis=1) @ jnp.ones((w.shape[-1], 4), w.dtype)

    def kinds(jitted, *args):       # the custom fusion kinds in the compiled program
        return set(re.findall(r'"kind":"(__\w+)"', jitted.lower(*args).compile().as_text()))

    g = _compile.jit(f)
    w = jnp.linspace(0.0, 1.0, 3 * 25 * 8).reshape(3, 25, 8)
    if _compile._float64_options() is None:
        pytest.skip("this backend or jaxlib does not take the float64 CPU options")
    if "__ynn_fusion" not in kinds(jax.jit(f), w, w):
        pytest.skip("this jaxlib makes no YNN fusions by default: nothing to switch off")
    assert "__ynn_fusion" not in kinds(g, w, w)
    w32 = w.astype(jnp.float32)
    assert kinds(g, w32, w32) == kinds(jax.jit(f), w32, w32)    # float32: exactly what plain jax.jit compiles
    np.testing.assert_allclose(g(w, w), f(w, w), rtol=1e-14)
    np.testing.assert_allclose(g(w32, w32), f(w32, w32), rtol=1e-6)
