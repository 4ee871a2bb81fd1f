"""The full car's rollout and streaming metrics as one fused native kernel (XLA FFI, CPU).

:func:`jaxsusp.simulate_metrics` runs the passive, Skyhook, LQR and PSMC cars through this kernel on the
CPU (``engine="auto"``, the default; ``engine="xla"`` keeps the XLA engine). It computes exactly what
the XLA engine does, :func:`jaxsusp.simulate.rollout` with :func:`jaxsusp.streaming.streaming_summary`'s
accumulator (the same RK4 and road interpolation, the same control laws with the force held over the
control period, the same statistics, the same ISO 2631-1 and band filters), and agrees with it to
rounding (tested). Reverse-mode derivatives (``jax.grad``) run natively too: the kernel's own adjoint
(``_native/adjoint.h``: checkpoints every :data:`ADJOINT_CHECKPOINT` samples, each segment replayed
and reversed). Forward mode (``jax.jvp``) is the XLA engine's JVP on the road the kernel drives on,
and so are both modes where the road itself is differentiated (:func:`with_derivatives`).

A road stream (:class:`jaxsusp.road.ISO8608Stream`, the sweeps' roads) is drawn by the kernel itself,
in one call for the whole run: the same threefry2x32 bits as ``jax.random`` for the same keys, mapped to
normals as ``jax.random.normal`` maps them (XLA's erfinv polynomial; the logarithm is the kernel's own,
so about 1 % of the normals differ from XLA's by 1-3 float32 ulp, and float64 metrics by ~1e-8
relative), then the same exact OU update and rear-wheel interpolation. Results do not depend on the
batch split, the thread count or ``chunk_steps``.

Why: XLA:CPU runs one RK4 step as a chain of small kernels over the batch, each streaming its
operands through memory; the kernel keeps a tile of 64 cars in the SIMD lanes of one loop, a car's
14 states in registers through the four stages (timings: ``python3 -m benchmarks rollout``, see
docs/performance.md).

The source, ``_native/rollout.cc``, is compiled on first use (:mod:`.build`). Where no compiler is
found or the build fails, :func:`available` says why and ``engine="auto"`` uses the XLA engine (with
one warning).

Modules: :mod:`.build` (compiling, caching and registering the library), :mod:`.layout` (the car's,
the controller's, the filters' and the road's rows for the kernel; what it can run), :mod:`.calls`
(the FFI calls and the adjoint's custom VJP), :mod:`.derivatives` (both modes on a native value).

Scope: the controllers :class:`~jaxsusp.controllers.Passive`, :class:`~jaxsusp.controllers.Skyhook`,
:class:`~jaxsusp.controllers.LQR` and :class:`~jaxsusp.controllers.PSMC` themselves (a subclass may
change the law: it runs on XLA), the ideal actuator (``actuator_tau = None``, in the plant and in the
controller's model) and the article's two-sided tyre (``tyre_liftoff = False``), float32 or float64;
anything else runs on XLA.
"""

from .build import FLAGS, available, build_library, cpu_threads
from .calls import ADJOINT_CHECKPOINT, road_noise, road_samples, rollout_statistics
from .derivatives import linear_call_batches, with_derivatives
from .layout import ROWS, filter_bank, unsupported

__all__ = ["available", "unsupported", "rollout_statistics", "road_noise", "road_samples", "with_derivatives",
           "cpu_threads", "build_library", "filter_bank", "linear_call_batches", "ADJOINT_CHECKPOINT", "FLAGS", "ROWS"]

