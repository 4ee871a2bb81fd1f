"""The native kernel's library: compiled from ``_native/rollout.cc`` on first use, cached, loaded and
registered with XLA; the worker threads it runs.

The source is compiled with the system's C++ compiler (``$CXX`` or ``g++``, C++17, against the XLA FFI
headers that jaxlib ships) into a cache directory (``$JAXSUSP_CACHE_DIR`` or ``~/.cache/jaxsusp``),
keyed by the source, the compiler, jaxlib and the CPU's instruction set, and written atomically.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading

import jax

__all__ = ["SOURCE", "HEADERS", "FLAGS", "TARGETS", "NOISE_TARGET", "VJP_TARGETS", "ROAD_TARGETS", "build_library",
           "available", "cpu_threads"]

SOURCE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "_native", "rollout.cc")
HEADERS = (os.path.join(os.path.dirname(SOURCE), "adjoint.h"),)      # included by SOURCE
# -fno-trapping-math lets GCC turn the clamps and selects of the lane loops into vector blends (no
# result changes: no reassociation, no fast-math)
FLAGS = ("-O3", "-march=native", "-fopenmp-simd", "-fno-math-errno", "-fno-trapping-math", "-std=c++17",
         "-shared", "-fPIC", "-pthread")
TARGETS = {"float32": ("jaxsusp_rollout_f32", "JaxsuspRolloutF32"),
           "float64": ("jaxsusp_rollout_f64", "JaxsuspRolloutF64")}
NOISE_TARGET = ("jaxsusp_road_noise", "JaxsuspRoadNoise")
VJP_TARGETS = {"float32": ("jaxsusp_rollout_vjp_f32", "JaxsuspRolloutVjpF32"),
               "float64": ("jaxsusp_rollout_vjp_f64", "JaxsuspRolloutVjpF64")}
ROAD_TARGETS = {"float32": ("jaxsusp_road_samples_f32", "JaxsuspRoadSamplesF32"),
                "float64": ("jaxsusp_road_samples_f64", "JaxsuspRoadSamplesF64")}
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


def build_library(compiler: str) -> str:
    """Compile the kernel, once per source, compiler, jaxlib and CPU.

    Args:
      compiler: the C++ compiler's path.

    Returns:
      The library's path in the cache directory.

    Raises:
      RuntimeError: the compiler failed (its message's last part attached).
      subprocess.CalledProcessError: ``compiler --version`` failed.
    """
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
    """Whether the kernel is built and registered with XLA; built on the first call, later calls are free.

    Returns:
      ``(True, the library's path)``, or ``(False, why not)``: no compiler, or the build failed.
    """
    with _lock:                   # the check and the cache together: one build and registration
        return _available()


@functools.cache
def _available() -> tuple[bool, str]:
    compiler = shutil.which(os.environ.get("CXX", "g++"))
    if compiler is None:
        return False, f"no C++ compiler found ({os.environ.get('CXX', 'g++')}; set CXX to one)"
    try:
        path = build_library(compiler)
        lib = ctypes.CDLL(path)
        for target, symbol in (*TARGETS.values(), NOISE_TARGET, *VJP_TARGETS.values(), *ROAD_TARGETS.values()):
            jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    except Exception as e:        # noqa: BLE001 -- any failure means: use the XLA engine
        return False, f"the native kernel could not be built: {e}"
    return True, path


available.cache_clear = _available.cache_clear      # forget the outcome (a test changes CXX)


def cpu_threads() -> int:
    """Worker threads of the kernel: ``$JAXSUSP_NUM_THREADS``, else the CPUs this process may use.

    Returns:
      The thread count, >= 1.

    Raises:
      ValueError: ``$JAXSUSP_NUM_THREADS`` is not a positive integer.
    """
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
