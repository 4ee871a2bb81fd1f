"""Test configuration: float64 available everywhere (tests choose float32 explicitly); XLA programs
compiled at LLVM level 1 (the suite is compile-bound), released when the process nears its limit
of memory mappings, and kept on disk for the session."""

import atexit
import gc
import os
import shutil
import sys
import tempfile

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
# a persistent compilation cache for this session (a fresh temporary directory, removed at exit,
# unless one is configured): a program compiled again (after the caches are cleared near the
# mapping limit below, or by a subprocess or notebook kernel, which inherit the environment) is loaded
# from disk instead (a compile here costs seconds, a load a fraction of that)
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxsusp-tests-jit-")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
    # every program, not only those compiling for over 1 s (JAX's default): a load is ~10x cheaper
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# The suite is compile-bound (most tests compile a few programs and run them on a handful of short
# roads), so it compiles with cheaper XLA:CPU code generation than users get: LLVM at level 1 (not 3)
# and the loop emitters instead of the MLIR fusion emitters. Both keep every test's tolerances;
# level 0 is not used, it changes rounding (no FMA contraction) in ways bitwise tests notice.
# JAXSUSP_TEST_USER_XLA=1 tests with the compiler settings users run; subprocesses and notebook
# kernels inherit the flags.
if os.environ.get("JAXSUSP_TEST_USER_XLA", "0") != "1":
    flags = os.environ.get("XLA_FLAGS", "")
    for flag, value in (("xla_backend_optimization_level", "1"), ("xla_cpu_use_fusion_emitters", "false")):
        if f"--{flag}" not in flags:
            flags = f"{flags} --{flag}={value}".strip()
    os.environ["XLA_FLAGS"] = flags
sys.path.insert(0, os.path.dirname(__file__))  # the independent reference model lives here

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
# start the backend now, with the environment's device count: the jaxsusp command (cli.main, which
# tests call in-process) asks for one host device per core when jax has not started yet, and a
# session that happened to begin with such a test would run every later test on 2 devices
jax.devices()


#: clear JAX's caches once the process holds this many memory mappings (Linux allows 65530)
_MAX_MAPPINGS = 40000


def _mappings() -> int:
    with open("/proc/self/maps", "rb") as f:
        return f.read().count(b"\n")


@pytest.fixture(autouse=True)
def _release_compiled_programs():
    """Every XLA:CPU executable holds ~300 memory mappings (one rollout program: 293), and Linux
    allows a process 65530 (``vm.max_map_count``): the whole suite in one process compiles more
    programs than that (at ~220 programs the next compile segfaulted inside XLA). JAX's caches are
    cleared once a test leaves the process with over :data:`_MAX_MAPPINGS`, a margin no single test
    comes near; until then later tests reuse the programs earlier ones compiled."""
    yield
    if sys.platform.startswith("linux") and _mappings() > _MAX_MAPPINGS:
        jax.clear_caches()
        gc.collect()

