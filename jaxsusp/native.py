"""The passive car's rollout and streaming metrics as one fused native kernel (XLA FFI, CPU).

:func:`jaxsusp.simulate_metrics` runs the passive car through this kernel on the CPU (``engine="auto"``,
the default; ``engine="xla"`` keeps the XLA engine). It computes exactly what the XLA engine does,
:func:`jaxsusp.simulate.rollout` with :func:`jaxsusp.streaming.streaming_summary`'s accumulator (the
same RK4 and road interpolation, the same statistics, the same ISO 2631-1 and band filters), and
agrees with it to rounding (tested). Only the primal runs natively: derivatives (``jax.grad``,
``jax.jvp``) are those of the XLA engine, through :func:`with_xla_derivatives`.

Why: XLA:CPU runs one RK4 step as a chain of small kernels over the batch, each streaming its
operands through memory; the kernel keeps a tile of 64 cars in the SIMD lanes of one loop, a car's
14 states in registers through the four stages (``benchmarks/RESULTS.md``, ``bench_rollout.py``).

The source, ``_native/passive_rk4.cc``, is compiled on first use with the system's C++ compiler
(``$CXX`` or ``g++``, C++17, against the XLA FFI headers that jaxlib ships) into a cache directory
(``$JAXSUSP_CACHE_DIR`` or ``~/.cache/jaxsusp``), keyed by the source, the compiler, jaxlib and the
CPU's instruction set, and written atomically. Where no compiler is found or the build fails,
:func:`available` says why and ``engine="auto"`` uses the XLA engine (with one warning).

Scope: the passive controller, the ideal actuator (``actuator_tau = None``) and the article's
two-sided tyre (``tyre_liftoff = False``), float32 or float64; anything else runs on XLA.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import metrics

__all__ = ["available", "unsupported", "passive_statistics", "with_xla_derivatives", "cpu_threads"]

SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_native", "passive_rk4.cc")
FLAGS = ("-O3", "-march=native", "-fopenmp-simd", "-fno-math-errno", "-std=c++17", "-shared", "-fPIC", "-pthread")
TARGETS = {"float32": ("jaxsusp_passive_rk4_f32", "JaxsuspPassiveF32"),
           "float64": ("jaxsusp_passive_rk4_f64", "JaxsuspPassiveF64")}
#: accumulator rows of the kernel (passive_rk4.cc): sums of squares and peaks of the three body
#: accelerations, per-corner deflection, tyre deflection, lift count and travel excess, then the
#: filter outputs (weighted RMS and VDV, band energies) from row ``N_FIXED`` on
ROWS = dict(sq=(0, 3), pk=(3, 6), d_sq=(6, 10), d_pk=(10, 14), zt_sq=(14, 18), zt_pk=(18, 22),
            lift=(22, 26), travel_ex=(26, 30))
N_FIXED = 30
_lock = threading.Lock()


def _cache_dir() -> str:
    return os.environ.get("JAXSUSP_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "jaxsusp")


def _cpu_flags() -> str:
    """The instruction set the build targets (-march=native): a cache shared between machines must
    not hand one machine's binary to another."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line
    except OSError:
        pass
    return platform.machine() + platform.processor()


def _build(compiler: str) -> str:
    """Compile the kernel (once per source, compiler, jaxlib and CPU) and return the library's path."""
    import jaxlib

    with open(SOURCE, "rb") as f:
        source = f.read()
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, check=True).stdout
    key = hashlib.sha256(b"\0".join([source, " ".join(FLAGS).encode(), version.encode(),
                                     jaxlib.__version__.encode(), _cpu_flags().encode()])).hexdigest()[:20]
    folder = _cache_dir()
    path = os.path.join(folder, f"passive_rk4-{key}.so")
    if os.path.exists(path):
        return path
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=folder)
    os.close(fd)
    try:
        cmd = [compiler, *FLAGS, "-I", jax.ffi.include_dir(), "-o", tmp, SOURCE]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
        os.replace(tmp, path)            # atomic: a concurrent build or a stop never leaves half a file
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


@functools.cache
def available() -> tuple[bool, str]:
    """``(True, library path)`` once the kernel is built and registered with XLA, else
    ``(False, why not)``. Built on the first call; later calls are free."""
    with _lock:
        compiler = shutil.which(os.environ.get("CXX", "g++"))
        if compiler is None:
            return False, f"no C++ compiler found ({os.environ.get('CXX', 'g++')}; set CXX to one)"
        try:
            path = _build(compiler)
            lib = ctypes.CDLL(path)
            for target, symbol in TARGETS.values():
                jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
        except Exception as e:        # noqa: BLE001 -- any failure means: use the XLA engine
            return False, f"the native kernel could not be built: {e}"
        return True, path


def cpu_threads() -> int:
    """Worker threads of the kernel: ``$JAXSUSP_NUM_THREADS``, else the CPUs this process may use."""
    value = os.environ.get("JAXSUSP_NUM_THREADS")
    if value:
        try:
            n = int(value)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"JAXSUSP_NUM_THREADS = {value!r} must be a positive integer")
        return n
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def unsupported(params, dtype) -> str | None:
    """Why the native kernel cannot run the passive car ``params`` in ``dtype`` (None: it can).
    Static facts only: the actuator and tyre models, the dtype and the backend. (The caller checks
    that the controller is the passive one.)"""
    if params.actuator_tau is not None:
        return "it runs the ideal actuator only (actuator_tau = None)"
    if params.tyre_liftoff:
        return "it runs the two-sided tyre only (tyre_liftoff = False)"
    if np.dtype(dtype).name not in TARGETS:
        return f"it runs float32 and float64 only (got {np.dtype(dtype).name})"
    if jax.default_backend() != "cpu":
        return f"it runs on the CPU only (the default backend is {jax.default_backend()})"
    ok, why = available()
    return None if ok else why


def _car_rows(params, B: int, dtype):
    """The per-car constants (17, B) of the kernel: ks kn kt c1 c2 c3 l/2 a b 1/m 1/Jy 1/Jx 1/mu F_s1..4."""
    row = lambda v: jnp.broadcast_to(jnp.asarray(v, dtype), (B,))  # noqa: E731
    p = params
    rows = [p.ks, p.kn, p.kt, p.c1, p.c2, p.c3, p.l / 2, p.a, p.b, 1 / p.m, 1 / p.Jy, 1 / p.Jx, 1 / p.mu]
    static = jnp.asarray(p.static_wheel_load(), dtype)
    static = jnp.broadcast_to(static.reshape((4, -1)), (4, B))     # (4,) for an unbatched car
    return jnp.concatenate([jnp.stack([row(v) for v in rows]), static], 0)


def _filter_bank(dt: float, weighted: bool, bands):
    """The biquad chains of the kernel: (sos (NSEC, 5), chains (NCH, 4), quartic chain, rows).

    A chain filters one body acceleration (0 heave, 1 pitch, 2 roll) through its own sections and
    adds y^2 to one accumulator row; ``rows`` maps the statistics of streaming_summary to them."""
    fs = 1.0 / dt
    sections, chains, rows = [], [], {}
    next_row = N_FIXED

    def chain(sos, signal):
        nonlocal next_row
        sos = np.asarray(sos, np.float64)
        lo = len(sections)
        sections.extend(np.stack([sos[:, 0], sos[:, 1], sos[:, 2], sos[:, 4], sos[:, 5]], 1))
        chains.append((signal, lo, len(sections), next_row))
        next_row += 1
        return next_row - 1

    quartic = -1
    if weighted:
        wk, we = metrics.weighting_sos("Wk", fs), metrics.weighting_sos("We", fs)
        rows["w_sq"] = (chain(wk, 0), chain(we, 1), chain(we, 2))
        quartic = 0
        rows["w4"] = next_row
        next_row += 1
    rows["bands"] = [tuple(chain(metrics.band_sos(lo, hi, fs), s) for s in range(3)) for lo, hi in bands]
    sos = np.asarray(sections, np.float64).reshape(-1, 5)
    return sos, np.asarray(chains, np.int32).reshape(-1, 4), quartic, rows, next_row


def passive_statistics(params, road, dt: float, x0, *, k0: int, weighted: bool, bands, travel_limit,
                       force_limit, chunk_steps: int, batch_first: bool = False, threads: int = 1) -> dict:
    """The passive car's rollout with :func:`jaxsusp.streaming.streaming_summary`'s statistics.

    Args:
      params: batch-last :class:`~jaxsusp.VehicleParams`.
      road: road samples (T, 4, B or 1), or (B or 1, T, 4) with ``batch_first``, or a road source
        (:class:`jaxsusp.road.ISO8608Stream`).
      dt: step [s]; ``x0``: :class:`~jaxsusp.model.CarState` with blocks (n, B).
      k0: the warm-up steps excluded from the statistics; ``weighted``, ``bands``, ``travel_limit``,
        ``force_limit``: as :func:`~jaxsusp.streaming.streaming_summary`.
      chunk_steps: steps per call of the kernel for a road source (its chunk length).
      threads: worker threads of the kernel (the cars' results do not depend on it).
    Returns the accumulator state of ``streaming_summary`` (its ``finalize`` gives the metrics).
    """
    ok, why = available()              # builds and registers the kernel on first use
    if not ok:
        raise RuntimeError(why)
    dtype = x0.body.dtype
    B = x0.body.shape[-1]
    target = TARGETS[np.dtype(dtype).name][0]
    sos, chains, quartic, rows, n_rows = _filter_bank(dt, weighted, bands)
    consts = (_car_rows(params, B, dtype), jnp.asarray(sos, dtype), jnp.asarray(chains))
    x = x0.to_vector()
    acc = jnp.zeros((n_rows, B), dtype)
    filt = jnp.zeros((len(sos), 2, B), dtype)
    bad = jnp.full((B,), -1, jnp.int32)
    attrs = dict(dt=np.float64(dt), eps=np.float64(params.damper_eps), k0=np.int64(k0),
                 travel_limit=np.float64(travel_limit or 0.0), div_defl=np.float64(metrics.DIVERGENCE_DEFLECTION),
                 quartic_chain=np.int64(quartic), quartic_row=np.int64(rows.get("w4", 0)),
                 threads=np.int64(threads))
    shapes = (jax.ShapeDtypeStruct(x.shape, dtype), jax.ShapeDtypeStruct(acc.shape, dtype),
              jax.ShapeDtypeStruct(filt.shape, dtype), jax.ShapeDtypeStruct(bad.shape, jnp.int32))
    kernel = jax.ffi.ffi_call(target, shapes, vmap_method="sequential")

    def run(q, start, state, with_last: bool, batch_first: bool = False):
        # a road with a batch axis of 1 (one road for every car) is read with a zero stride: no copy
        return kernel(q.astype(dtype), *state[:1], consts[0], *state[1:], consts[1], consts[2],
                      jnp.asarray(start, jnp.int32).reshape(1), with_last=np.int64(with_last),
                      batch_first=np.int64(batch_first), **attrs)

    state = (x, acc, filt, bad)
    if isinstance(road, (jax.Array, np.ndarray)):
        state = run(road, 0, state, True, batch_first)
    else:
        n_steps = road.n_steps
        C = min(chunk_steps, n_steps)
        n_chunks, rem = divmod(n_steps, C)

        def body(carry, c):
            state, rstate = carry
            q, rstate = road.chunk(rstate, c * C, C)
            return (run(q, c * C, state, False), rstate), q[-1]

        (state, rstate), q_ends = jax.lax.scan(body, (state, road.init(dtype)),
                                               jnp.arange(n_chunks, dtype=jnp.int32))
        q_last = q_ends[-1]
        if rem:
            q, rstate = road.chunk(rstate, n_chunks * C, rem)
            state = run(q, n_chunks * C, state, False)
            q_last = q[-1]
        state = run(q_last[None], n_steps, state, True)     # the last sample, t = T dt
    x, acc, filt, bad = state
    z = jnp.zeros((B,), dtype)
    st = {name: acc[lo:hi] for name, (lo, hi) in ROWS.items()}
    st.update(u_sq=z, u_pk=z, pwr=z, du_sq=z, u_prev=jnp.zeros((4, B), dtype), bad_step=bad)
    if weighted:
        st["w_sq"] = acc[jnp.asarray(rows["w_sq"])]
        st["w4"] = acc[rows["w4"]]
    st["bands"] = [(None, acc[jnp.asarray(r)]) for r in rows["bands"]]
    if travel_limit is None:
        del st["travel_ex"]
    if force_limit is not None:
        st["force_ex"] = z                  # the passive car's actuators exert no force
    return st


def with_xla_derivatives(native_fn, xla_fn):
    """``native_fn`` for values, ``xla_fn`` (the same function on the XLA engine) for derivatives.

    A :func:`jax.custom_jvp` whose rule is ``jax.jvp(xla_fn, ...)``: forward and reverse mode
    (JAX transposes the linearised rule) both differentiate the XLA engine, so gradients are the
    engine's exactly, and a call that is not differentiated runs natively."""
    fn = jax.custom_jvp(native_fn)
    fn.defjvp(lambda primals, tangents: jax.jvp(xla_fn, primals, tangents))
    return fn
