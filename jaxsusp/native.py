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
14 states in registers through the four stages (``benchmarks/RESULTS.md``, ``bench_rollout.py``).

The source, ``_native/rollout.cc``, is compiled on first use with the system's C++ compiler
(``$CXX`` or ``g++``, C++17, against the XLA FFI headers that jaxlib ships) into a cache directory
(``$JAXSUSP_CACHE_DIR`` or ``~/.cache/jaxsusp``), keyed by the source, the compiler, jaxlib and the
CPU's instruction set, and written atomically. Where no compiler is found or the build fails,
:func:`available` says why and ``engine="auto"`` uses the XLA engine (with one warning).

Scope: the controllers :class:`~jaxsusp.controllers.Passive`, :class:`~jaxsusp.controllers.Skyhook`,
:class:`~jaxsusp.controllers.LQR` and :class:`~jaxsusp.controllers.PSMC` themselves (a subclass may
change the law: it runs on XLA), the ideal actuator (``actuator_tau = None``, in the plant and in the
controller's model) and the article's two-sided tyre (``tyre_liftoff = False``), float32 or float64;
anything else runs on XLA.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import metrics
from .road import _split_delay

__all__ = ["available", "unsupported", "rollout_statistics", "road_noise", "road_samples", "with_derivatives", "cpu_threads"]

SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_native", "rollout.cc")
HEADERS = (os.path.join(os.path.dirname(SOURCE), "adjoint.h"),)      # included by SOURCE
# -fno-trapping-math lets GCC turn the clamps and selects of the lane loops into vector blends (no
# result changes: no reassociation, no fast-math)
FLAGS = ("-O3", "-march=native", "-fopenmp-simd", "-fno-math-errno", "-fno-trapping-math", "-std=c++17",
         "-shared", "-fPIC", "-pthread")
TARGETS = {"float32": ("jaxsusp_rollout_f32", "JaxsuspRolloutF32"),
           "float64": ("jaxsusp_rollout_f64", "JaxsuspRolloutF64")}
#: accumulator rows of the kernel (rollout.cc): sums of squares and peaks of the three body
#: accelerations, per-corner deflection, tyre deflection, lift count and travel excess, the
#: actuator forces' sums (U^2, peak, positive power, dU^2), the last force and its excess, then the
#: filter outputs (weighted RMS and VDV, band energies) from row ``N_FIXED`` on
ROWS = dict(sq=(0, 3), pk=(3, 6), d_sq=(6, 10), d_pk=(10, 14), zt_sq=(14, 18), zt_pk=(18, 22),
            lift=(22, 26), travel_ex=(26, 30), u_sq=30, u_pk=31, pwr=32, du_sq=33, u_prev=(34, 38),
            force_ex=38)
N_FIXED = 39
NOISE_TARGET = ("jaxsusp_road_noise", "JaxsuspRoadNoise")
VJP_TARGETS = {"float32": ("jaxsusp_rollout_vjp_f32", "JaxsuspRolloutVjpF32"),
               "float64": ("jaxsusp_rollout_vjp_f64", "JaxsuspRolloutVjpF64")}
ROAD_TARGETS = {"float32": ("jaxsusp_road_samples_f32", "JaxsuspRoadSamplesF32"),
                "float64": ("jaxsusp_road_samples_f64", "JaxsuspRoadSamplesF64")}
#: samples between the adjoint's checkpoints (adjoint.h): memory (L / K + 1) x (the state's rows) per car,
#: and a replay buffer of K samples per worker thread
ADJOINT_CHECKPOINT = 32
#: the controllers of the kernel (rollout.cc), by class name
KINDS = {"Passive": 0, "Skyhook": 1, "LQR": 2, "PSMC": 3}
MAX_MEMBERSHIPS = 9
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

    source = b""
    for name in (SOURCE, *HEADERS):
        with open(name, "rb") as f:
            source += f.read()
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, check=True).stdout
    key = hashlib.sha256(b"\0".join([source, " ".join(FLAGS).encode(), version.encode(),
                                     jaxlib.__version__.encode(), _cpu_flags().encode()])).hexdigest()[:20]
    folder = _cache_dir()
    path = os.path.join(folder, f"rollout-{key}.so")
    if os.path.exists(path):
        return path
    os.makedirs(folder, exist_ok=True)
    # one build per key at a time across processes (test workers, sweep processes start together): the
    # others wait for it (a minute of compiling) instead of repeating it
    with _file_lock(os.path.join(folder, "build.lock")):
        if os.path.exists(path):
            return path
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


@contextlib.contextmanager
def _file_lock(name: str):
    """An exclusive advisory lock on the file ``name`` (``fcntl.flock``; none where it does not exist)."""
    try:
        import fcntl
    except ImportError:                  # not POSIX: concurrent builds stay correct (atomic rename)
        yield
        return
    with open(name, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def available() -> tuple[bool, str]:
    """``(True, library path)`` once the kernel is built and registered with XLA, else
    ``(False, why not)``. Built on the first call; later calls are free."""
    with _lock:                   # the check and the cache together: one build and registration
        return _available()


@functools.cache
def _available() -> tuple[bool, str]:
    compiler = shutil.which(os.environ.get("CXX", "g++"))
    if compiler is None:
        return False, f"no C++ compiler found ({os.environ.get('CXX', 'g++')}; set CXX to one)"
    try:
        path = _build(compiler)
        lib = ctypes.CDLL(path)
        for target, symbol in (*TARGETS.values(), NOISE_TARGET, *VJP_TARGETS.values(), *ROAD_TARGETS.values()):
            jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    except Exception as e:        # noqa: BLE001 -- any failure means: use the XLA engine
        return False, f"the native kernel could not be built: {e}"
    return True, path


available.cache_clear = _available.cache_clear      # forget the outcome (a test changes CXX)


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


def unsupported(params, controller, dtype, road=None) -> str | None:
    """Why the native kernel cannot run the car ``params`` under ``controller`` in ``dtype`` on ``road``
    (None: it can). Static facts only: the controller's class, the actuator and tyre models, the dtype,
    the backend and, for a road stream, the random number generator its keys are for."""
    controller = _law(controller)
    kind = type(controller).__name__
    from . import controllers

    # the classes themselves: a subclass may override update (the kernel knows these laws only)
    if type(controller) not in (controllers.Passive, controllers.Skyhook, controllers.LQR, controllers.PSMC):
        return (f"it runs the Passive, Skyhook, LQR and PSMC controllers themselves (got {kind}; a subclass "
                f"may change the law)")
    if params.actuator_tau is not None:
        return "it runs the ideal actuator only (actuator_tau = None)"
    if params.tyre_liftoff:
        return "it runs the two-sided tyre only (tyre_liftoff = False)"
    model = getattr(controller, "model", None)
    # Skyhook's law does not use its model's actuator (LQR's gain and PSMC's prediction do)
    if kind != "Skyhook" and model is not None and model.actuator_tau is not None:
        return (f"it runs controllers designed for the ideal actuator only (the {kind} model's actuator_tau "
                f"is {model.actuator_tau!r}; model_actuator_tau=None designs for the ideal one)")
    # the caller's layout: batch axes lead, the memberships are the last axis
    if kind == "PSMC" and not 1 <= np.shape(controller.centres)[-1] <= MAX_MEMBERSHIPS:
        return f"it runs 1 to {MAX_MEMBERSHIPS} fuzzy memberships per input (got {np.shape(controller.centres)[-1]})"
    if np.dtype(dtype).name not in TARGETS:
        return f"it runs float32 and float64 only (got {np.dtype(dtype).name})"
    if road is not None and not isinstance(road, (jax.Array, np.ndarray)):
        impl = str(jax.config.jax_default_prng_impl)
        if np.shape(road.keys)[0] != 2 or impl != "threefry2x32" or not jax.config.jax_threefry_partitionable:
            return (f"it draws road streams with JAX's default generator only (threefry2x32, partitionable; "
                    f"got {impl}, keys of {np.shape(road.keys)[0]} words)")
    if jax.default_backend() != "cpu":
        return f"it runs on the CPU only (the default backend is {jax.default_backend()})"
    ok, why = available()
    return None if ok else why


def _law(controller):
    """The controller whose law runs: a :class:`~jaxsusp.controllers.Designed` wrapper (a design
    computed once, as the sweeps build them) runs its inner controller's law."""
    from .controllers.base import Designed

    while type(controller) is Designed:
        controller = controller.inner
    return controller


def _rows(value, event_shape, B: int, dtype):
    """A leaf of event shape ``event_shape`` with or without a trailing batch axis -> (prod, B) rows."""
    v = jnp.asarray(value, dtype)
    if v.ndim == len(event_shape):
        v = v[..., None]
    return jnp.broadcast_to(v, tuple(event_shape) + (B,)).reshape(-1, B)


def _controller_rows(controller, params, x0, q0, dt_control: float, B: int, dtype):
    """The kernel's view of ``controller`` (prepared, batch-last): ``(kind, constants (NCP, B),
    state (NS, B), flags, memberships, the model's damper eps)``; layouts in rollout.cc."""
    from .controllers.base import Observation
    from .model import car_matrices

    controller = _law(controller)          # prepared: a Designed's inner controller carries its design
    kind = KINDS[type(controller).__name__]
    rows = functools.partial(_rows, B=B, dtype=dtype)
    one = jnp.zeros((1, B), dtype)
    if kind == KINDS["Passive"]:
        return kind, one, one, 0, 0, 0.0
    model = controller.model
    big = jnp.asarray(np.inf, dtype)
    u_max = lambda c: rows(big if c.u_max is None else c.u_max, ())  # noqa: E731
    if kind == KINDS["Skyhook"]:
        P = car_matrices(model).P
        ctl = jnp.concatenate([rows(P, (4, 3)), rows(controller.c_sky, ()), rows(model.c1, ()),
                               u_max(controller)])
        return kind, ctl, one, int(bool(controller.ideal)), 0, float(model.damper_eps)
    if kind == KINDS["LQR"]:
        ctl = jnp.concatenate([rows(controller.gain, (4, 18)), u_max(controller)])
        return kind, ctl, one, 0, 0, float(model.damper_eps)
    c = controller
    n = int(np.shape(c.centres)[2])
    mats = car_matrices(model)
    om = 2 * math.pi * jnp.asarray(c.ref_hz, dtype)          # as PSMC.update computes it
    ctl = jnp.concatenate([
        rows(c.gain, (4, 3)), rows(c.attitude, (3, 4)), rows(mats.P, (4, 3)), rows(mats.G, (3, 4)),
        rows(c.k1, (3,)), rows(c.k0, (3,)), rows(c.eta, (3,)), rows(1 / jnp.asarray(c.eps, dtype), (3,)),
        rows(1 / jnp.asarray(c.T, dtype), ()),
        rows(c.rate, ()), rows(c.M0, ()), rows(om, ()), rows(c.ref_zeta, ()), rows(c.groundhook, ()),
        u_max(c), rows(model.ks, ()), rows(model.kn, ()), rows(model.c1, ()), rows(model.c2, ()),
        rows(model.c3, ()), rows(c.centres, (3, 2, n)), rows(1 / jnp.asarray(c.widths, dtype), (3, 2, n))])
    st = c.init(Observation(jnp.zeros((), dtype), x0, q0, dt_control))
    state = jnp.concatenate([rows(st.int_e, (3,)), rows(st.y_r, (3,)), rows(st.dy_r, (3,)),
                             rows(st.w, (3, n * n))])
    flags = 2 * (c.reference == "lowpass") + 4 * (c.robust == "sat")
    return kind, ctl, state, flags, n, float(model.damper_eps)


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


def rollout_statistics(params, controller, road, dt: float, x0, *, n_sub: int, k0: int, weighted: bool, bands,
                       travel_limit, force_limit, batch_first: bool = False,
                       threads: int = 1, adjoint: bool = False) -> dict:
    """The car's rollout under ``controller`` with :func:`jaxsusp.streaming.streaming_summary`'s statistics.

    Args:
      params: batch-last :class:`~jaxsusp.VehicleParams`; ``controller``: a prepared, batch-last
        controller that :func:`unsupported` accepts.
      road: road samples (T, 4, B or 1), or (B or 1, T, 4) with ``batch_first``, or an
        :class:`jaxsusp.road.ISO8608Stream`, which the kernel draws itself (JAX's threefry bits for
        the same keys, so the same road to float32 rounding of the normals; see rollout.cc).
      dt: step [s]; ``n_sub``: steps per control period; ``x0``: :class:`~jaxsusp.model.CarState`
        with blocks (n, B).
      k0: the warm-up steps excluded from the statistics; ``weighted``, ``bands``, ``travel_limit``,
        ``force_limit``: as :func:`~jaxsusp.streaming.streaming_summary`.
      threads: worker threads of the kernel (the cars' results do not depend on it).
      adjoint: reverse-mode derivatives by the kernel's own adjoint (adjoint.h: checkpoints every
        ``ADJOINT_CHECKPOINT`` samples, segments replayed backwards), for the car's, the controller's
        and the initial state's values; the road gets no cotangent (a stream is drawn into samples
        first), so only where the road is not differentiated (``simulate_metrics`` checks).
    Returns the accumulator state of ``streaming_summary`` (its ``finalize`` gives the metrics).
    """
    ok, why = available()              # builds and registers the kernel on first use
    if not ok:
        raise RuntimeError(why)
    dtype = x0.body.dtype
    B = x0.body.shape[-1]
    target = TARGETS[np.dtype(dtype).name][0]
    sos, chains, quartic, rows, n_rows = _filter_bank(dt, weighted, bands)
    if isinstance(road, (jax.Array, np.ndarray)):
        q_first = road[:, 0] if batch_first else road[0]                  # (B or 1, 4) or (4, B or 1)
        q_first = jnp.broadcast_to(q_first.T if batch_first else q_first, (4, B)).astype(dtype)
    else:
        q_first = jnp.broadcast_to(road.first(dtype), (4, B))
    kind, ctl, cstate, flags, n_mf, model_eps = _controller_rows(controller, params, x0, q_first,
                                                                 dt * n_sub, B, dtype)
    consts = (_car_rows(params, B, dtype), ctl, jnp.asarray(sos, dtype), jnp.asarray(chains))
    x = x0.to_vector()
    acc = jnp.zeros((n_rows, B), dtype)
    filt = jnp.zeros((len(sos), 2, B), dtype)
    bad = jnp.full((B,), -1, jnp.int32)
    attrs = dict(dt=np.float64(dt), eps=np.float64(params.damper_eps), k0=np.int64(k0),
                 travel_limit=np.float64(travel_limit or 0.0), force_limit=np.float64(force_limit or 0.0),
                 div_defl=np.float64(metrics.DIVERGENCE_DEFLECTION),
                 quartic_chain=np.int64(quartic), quartic_row=np.int64(rows.get("w4", 0)),
                 threads=np.int64(threads), kind=np.int64(kind), n_sub=np.int64(n_sub), flags=np.int64(flags),
                 n_mf=np.int64(n_mf), model_eps=np.float64(model_eps))
    shapes = (jax.ShapeDtypeStruct(x.shape, dtype), jax.ShapeDtypeStruct(acc.shape, dtype),
              jax.ShapeDtypeStruct(filt.shape, dtype), jax.ShapeDtypeStruct(bad.shape, jnp.int32),
              jax.ShapeDtypeStruct(cstate.shape, dtype))
    generated = not isinstance(road, (jax.Array, np.ndarray))
    stream = (road.n_tracks, road.history, road.n_steps) if generated else None
    if adjoint:
        # a stream is drawn by the kernel's forward pass, which keeps its tracks for the adjoint's
        # replay; a caller's layout or a shared road is made (L + 1, 4, B)
        if generated:
            road = _road_constants(road, dtype)
        else:
            road = jnp.moveaxis(road, 0, -1) if batch_first else road
            road = jnp.broadcast_to(road.astype(dtype), road.shape[:2] + (B,))
        cfg = _AdjointConfig(np.dtype(dtype).name, tuple(sorted(attrs.items())), tuple(shapes), stream)
        x, acc, filt, bad, _ = _adjoint_kernel(cfg, road, consts[0], consts[1], cstate, x, acc, filt, bad,
                                               consts[2], consts[3])
    else:
        kernel = jax.ffi.ffi_call(target, shapes + (jax.ShapeDtypeStruct((1, 1, 1), dtype),) * 2,
                                  vmap_method="sequential")
        if generated:                 # an ISO8608Stream: the kernel draws the road itself, in one call
            gen = _road_constants(road, dtype)
            road = jnp.zeros((1, 4, 1), dtype)              # not read
        else:
            gen = _no_stream(dtype)
        # a road with a batch axis of 1 (one road for every car) is read with a zero stride: no copy
        x, acc, filt, bad, _, _, _ = kernel(road.astype(dtype), x, consts[0], acc, filt, bad, consts[1], cstate,
                                         consts[2], consts[3], jnp.zeros((1,), jnp.int32), *gen,
                                         with_last=np.int64(1), batch_first=np.int64(batch_first and not generated),
                                         ckpt_every=np.int64(0), **attrs, **_stream_attrs(stream))
    st = {name: (acc[r[0]:r[1]] if isinstance(r, tuple) else acc[r]) for name, r in ROWS.items()}
    st["bad_step"] = bad
    if weighted:
        st["w_sq"] = acc[jnp.asarray(rows["w_sq"])]
        st["w4"] = acc[rows["w4"]]
    st["bands"] = [(None, acc[jnp.asarray(r)]) for r in rows["bands"]]
    if travel_limit is None:
        del st["travel_ex"]
    if force_limit is None:
        del st["force_ex"]
    return st


def _road_constants(road, dtype):
    """A stream's kernel inputs: keys (2, B) uint32, (a, b, frac) (3, B) and the rear delays (B,) int32."""
    a, b, ds = road._ou(dtype)
    B = road.keys.shape[-1]
    if road.layout == "delayed":
        whole, frac = _split_delay(road.wheelbase.astype(dtype) / ds, dtype, road.history - 2)
    else:
        whole, frac = jnp.zeros((B,), jnp.int32), jnp.zeros((B,), dtype)
    return (jnp.asarray(road.keys, jnp.uint32), jnp.stack([a, b, frac]).astype(dtype),
            jnp.broadcast_to(whole.astype(jnp.int32), (B,)))


def _no_stream(dtype):
    """:func:`_road_constants`' placeholders where the road is given (not read)."""
    return jnp.zeros((2, 1), jnp.uint32), jnp.zeros((3, 1), dtype), jnp.zeros((1,), jnp.int32)


def _stream_attrs(stream):
    """The kernel's road attributes for ``stream`` = (tracks, history, steps), or None: a given road."""
    n_tracks, history, steps = stream or (0, 0, 0)
    return dict(road_tracks=np.int64(n_tracks), road_history=np.int64(history), road_steps=np.int64(steps))


def road_samples(road, dtype, threads: int = 1):
    """The samples (L + 1, 4, B) of the road stream ``road`` that the kernel draws inside a rollout
    (the same values: the XLA engine's forward mode reads them)."""
    keys, consts, whole = _road_constants(road, dtype)
    out = jax.ShapeDtypeStruct((road.n_steps + 1, 4, keys.shape[1]), dtype)
    call = jax.ffi.ffi_call(ROAD_TARGETS[np.dtype(dtype).name][0], out, vmap_method="sequential")
    return call(keys, consts, whole, road_tracks=np.int64(road.n_tracks), road_history=np.int64(road.history),
                threads=np.int64(threads))


class _AdjointConfig(NamedTuple):
    """The static part of an adjoint kernel call (hashable: a custom_vjp's nondiff argument); ``stream``
    (tracks, history, steps) where the kernel draws the road (then ``road`` is :func:`_road_constants`'
    tuple), None for given samples (L + 1, 4, B)."""

    dtype: str
    attrs: tuple
    shapes: tuple
    stream: tuple | None


def _forward_call(cfg, road, car, ctl, cst, x, acc, filt, bad, sos, chains, ckpt_every):
    """The kernel's forward pass: the five outputs, the checkpoints every ``ckpt_every`` samples (0:
    none) and, for a stream with checkpoints, the tracks it drew (L + 1, n_tracks, B)."""
    dtype = np.dtype(cfg.dtype)
    attrs = dict(cfg.attrs)
    B = x.shape[1]
    if cfg.stream:
        L = cfg.stream[2]
        gen, q = road, jnp.zeros((1, 4, 1), dtype)                # q not read
    else:
        L = road.shape[0] - 1
        gen, q = _no_stream(dtype), road
    n_ck = (L // ckpt_every + 1) if ckpt_every else 1
    nck = (14 + 4 + acc.shape[0] + 2 * filt.shape[0] + cst.shape[0] * (attrs["kind"] == KINDS["PSMC"])
           if ckpt_every else 1)
    ck_shape = (n_ck, nck, B) if ckpt_every else (1, 1, 1)
    tr_shape = (L + 1, cfg.stream[0], B) if cfg.stream and ckpt_every else (1, 1, 1)
    kernel = jax.ffi.ffi_call(TARGETS[cfg.dtype][0], cfg.shapes + (jax.ShapeDtypeStruct(ck_shape, dtype),
                                                                   jax.ShapeDtypeStruct(tr_shape, dtype)),
                              vmap_method="sequential")
    return kernel(q, x, car, acc, filt, bad, ctl, cst, sos, chains, jnp.zeros((1,), jnp.int32), *gen,
                  with_last=np.int64(1), batch_first=np.int64(0), ckpt_every=np.int64(ckpt_every),
                  **_stream_attrs(cfg.stream), **attrs)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _adjoint_kernel(cfg, road, car, ctl, cst, x, acc, filt, bad, sos, chains):
    return _forward_call(cfg, road, car, ctl, cst, x, acc, filt, bad, sos, chains, 0)[:5]


def _adjoint_fwd(cfg, road, car, ctl, cst, x, acc, filt, bad, sos, chains):
    out = _forward_call(cfg, road, car, ctl, cst, x, acc, filt, bad, sos, chains, ADJOINT_CHECKPOINT)
    # the replay's road: the stream's tracks as drawn (and its constants), or the given samples
    replay = (out[6],) + tuple(road[1:]) if cfg.stream else (road,)
    return out[:5], (replay, car, ctl, cst, x, acc, filt, bad, sos, chains, out[5])


def _adjoint_bwd(cfg, res, cts):
    replay, car, ctl, cst, x, acc, filt, bad, sos, chains, ckpt = res
    ct_x, ct_acc, ct_filt, _, ct_cst = cts
    dtype = np.dtype(cfg.dtype)
    attrs = dict(cfg.attrs)
    keep = ("dt", "eps", "k0", "travel_limit", "force_limit", "quartic_chain", "quartic_row", "threads", "kind",
            "n_sub", "flags", "n_mf", "model_eps")
    outs = tuple(jax.ShapeDtypeStruct(a.shape, dtype) for a in (x, car, acc, filt, ctl, cst))
    call = jax.ffi.ffi_call(VJP_TARGETS[cfg.dtype][0], outs, vmap_method="sequential")
    if cfg.stream:
        q, rconst, rwhole = replay
        road_ct = (_float0((2, x.shape[1])), jnp.zeros_like(rconst), _float0(rwhole.shape))
    else:
        (q,) = replay
        _, rconst, rwhole = _no_stream(dtype)
        road_ct = jnp.zeros_like(q)
    lx0, lcar, lacc0, lfilt0, lctl, lcst0 = call(
        q, car, ctl, sos, chains, ckpt, ct_x.astype(dtype), ct_acc.astype(dtype), ct_filt.astype(dtype),
        ct_cst.astype(dtype), rconst, rwhole, ckpt_every=np.int64(ADJOINT_CHECKPOINT),
        road_tracks=np.int64(cfg.stream[0] if cfg.stream else 0), **{k: attrs[k] for k in keep})
    if attrs["kind"] != KINDS["PSMC"]:
        lcst0 = jnp.zeros_like(cst)                  # the placeholder row of a stateless controller
    return (road_ct, lcar, lctl, lcst0, lx0, lacc0, lfilt0, _float0(bad.shape), jnp.zeros_like(sos),
            _float0(chains.shape))


def _float0(shape):
    """The cotangent of an integer array of ``shape``."""
    return np.zeros(shape, jax.dtypes.float0)


_adjoint_kernel.defvjp(_adjoint_fwd, _adjoint_bwd)


def road_noise(keys, start: int, length: int, n_tracks: int):
    """The standard normal road increments the kernel draws for a road stream, (length, n_tracks, B)
    float32, at samples ``start .. start + length - 1`` of each car's key (``keys`` (2, B) uint32
    key data): what :func:`jaxsusp.road.track_noise` draws with ``jax.random``, bit for bit in the
    threefry bits, to float32 rounding in the normals (a check of the generator)."""
    ok, why = available()
    if not ok:
        raise RuntimeError(why)
    keys = jnp.asarray(keys, jnp.uint32)
    out = jax.ShapeDtypeStruct((length, n_tracks, keys.shape[1]), jnp.float32)
    return jax.ffi.ffi_call(NOISE_TARGET[0], out)(keys, start=np.int64(start), n_tracks=np.int64(n_tracks))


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
    try:
        from jax.custom_derivatives import linear_call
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
    """``native_fn(params, controller, road, x0)`` for values; reverse mode by ``adjoint_fn`` (the same
    function on the kernel with its own adjoint, ``rollout_statistics(adjoint=True)``), forward mode
    by ``xla_fn`` (the same function on the XLA engine).

    A :func:`jax.custom_jvp` whose tangent is a :func:`jax.custom_derivatives.linear_call`: forward mode
    evaluates its callee, the XLA engine's JVP; reverse mode transposes it, which is the kernel's
    adjoint, so ``jax.grad`` never runs the XLA engine. The XLA engine's derivatives are used whole
    (its ``jax.jvp`` for the tangent, JAX's transpose of it for reverse mode) where the adjoint does not
    apply: ``adjoint_fn`` None or a differentiated road. Forward mode batched over tangents
    (``jax.jacfwd``, ``vmap`` of ``jvp``) evaluates the callee batched
    (:func:`linear_call_batches`). ``drawn(road)``: the road as the kernel drives on it, for
    the XLA engine's JVP (a stream's samples as the kernel draws them, :func:`road_samples`), so that
    forward and reverse mode differentiate the same values."""
    from jax.custom_derivatives import SymbolicZero, linear_call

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
