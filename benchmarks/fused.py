"""How fast a fused C kernel runs the passive rollout, against numba and jaxsusp (issue 2's target).

Issue 2 asks for the passive rollout at 3x a numba ``prange`` peer in float32 and ahead of it in
float64; the ``rollout`` benchmark measures it (for the XLA engine and the library's own native kernel,
:mod:`jaxsusp.native`). This one measures, in one process
and on the same roads (1024 cars x 10 s, dt = 1 ms, the RK4 and road convention of ``peers.py``):

* ``numba``: ``peers.rk4_rollout_numba`` (one car per ``prange`` iteration, its 14 states in scalars);
* ``C SIMD``: ``fused_peer.c``, the same arithmetic with the batch last and a tile of 64 cars in the
  SIMD lanes of one ``omp simd`` loop (a car's states stay in registers through the four stages),
  compiled here with ``gcc -O3 -march=native -fopenmp -fno-math-errno`` (no fast-math) and called
  through ctypes, OpenMP threads = cores;
* ``jaxsusp``: ``simulate_metrics(car, passive(), q, dt, weighted=False, bands=())`` (the
  ``kernel`` variant of the ``rollout`` benchmark, on the default engine: the native kernel), one XLA
  host device per core.

It prints vehicle-seconds per wall-second (best of ``--repeats`` calls after a warm-up) and the
ratios to numba, checks that C and numba agree (sum of squared heave acceleration and final
state), and writes the figures to ``benchmarks/results/fused-<stamp>.json`` (``--results-dir``).
Needs gcc with OpenMP and numba (the ``bench`` extra); about 1 minute on 2 cores.

    python3 -m benchmarks fused [--batch 1024] [--seconds 10] [--repeats 3] [--quick]
"""
from __future__ import annotations

import argparse
import ctypes
import os
import shutil
import subprocess
import tempfile

N_CORES = os.cpu_count() or 1
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={N_CORES}")
os.environ.setdefault("OMP_NUM_THREADS", str(N_CORES))

import numpy as np  # noqa: E402

from . import harness  # noqa: E402
from .harness import HERE, best_of, md_table  # noqa: E402
from .peers import PAPER, _constants, params_tuple, rk4_rollout_numba  # noqa: E402

TILE = 64


def build(workdir: str) -> ctypes.CDLL:
    """Compile fused_peer.c into ``workdir`` and load it."""
    if shutil.which("gcc") is None:
        raise SystemExit("the fused benchmark needs gcc (with OpenMP) to build fused_peer.c")
    lib = os.path.join(workdir, "libfused_peer.so")
    cmd = ["gcc", "-O3", "-march=native", "-fopenmp", "-fno-math-errno", "-shared", "-fPIC", "-o", lib,
           os.path.join(HERE, "fused_peer.c"), "-lm"]
    subprocess.run(cmd, check=True)
    return ctypes.CDLL(lib)


def fused(lib, qT: np.ndarray, c: tuple, dt: float):
    """(sum of squared heave acceleration (B,), final states (B, 14)) of the C kernel; qT (T, 4, B)."""
    T, _, B = qT.shape
    if B % TILE:
        raise ValueError(f"the batch ({B}) must be a multiple of {TILE} for the C kernel")
    single = qT.dtype == np.float32
    fn, ct = (lib.rk4_f32, ctypes.c_float) if single else (lib.rk4_f64, ctypes.c_double)
    fn.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_void_p, ct, ctypes.c_void_p,
                   ctypes.c_void_p]
    s, xf, cc = np.zeros(B, qT.dtype), np.zeros((14, B), qT.dtype), np.asarray(c, qT.dtype)
    ptr = lambda a: a.ctypes.data_as(ctypes.c_void_p)  # noqa: E731
    fn(ptr(qT), T, B, ptr(cc), ct(dt), ptr(s), ptr(xf))
    return s, xf.T


DEFAULTS = dict(batch=1024, seconds=10.0, repeats=3)
QUICK = dict(batch=128, seconds=0.5, repeats=2)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python3 -m benchmarks fused", description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=None, help="cars (a multiple of 64; default 1024, quick 128)")
    ap.add_argument("--seconds", type=float, default=None, help="simulated seconds per car (default 10, quick 0.5)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls (best of; default 3, quick 2)")
    harness.add_common(ap)
    args = ap.parse_args(argv)
    harness.fill_defaults(args, DEFAULTS, QUICK)
    return args


def main(argv=None):
    args = parse_args(argv)
    run = harness.Run("fused", argv, args.kind, dict(batch=args.batch, seconds=args.seconds, dt=1e-3,
                                                      repeats=args.repeats, tile=TILE, road="synthetic random walk",
                                                      omp_threads=os.environ.get("OMP_NUM_THREADS")))
    import jax

    import jaxsusp as js
    dt = 1e-3
    T = int(round(args.seconds / dt)) + 1
    rng = np.random.default_rng(0)
    base = np.cumsum(rng.standard_normal((args.batch, T, 4)), axis=1) * 2e-4      # the peers.py test road
    p = params_tuple(PAPER)
    rows, checks = [], []
    with tempfile.TemporaryDirectory() as tmp:
        lib = build(tmp)
        for precision in ("float32", "float64"):
            jax.config.update("jax_enable_x64", precision == "float64")
            q = base.astype(precision)
            qT = np.ascontiguousarray(np.transpose(q, (1, 2, 0)))
            c = _constants(p, q.dtype)
            car, ctrl, qj = js.VehicleParams.paper(), js.controllers.passive(), jax.numpy.asarray(q)
            run_jax = lambda: jax.block_until_ready(js.simulate_metrics(  # noqa: E731
                car, ctrl, qj, dt, weighted=False, bands=())["heave_acc_rms"])
            t = {"numba": best_of(lambda: rk4_rollout_numba(p, q, dt), args.repeats),
                 "C SIMD": best_of(lambda: fused(lib, qT, c, dt), args.repeats),
                 "jaxsusp": best_of(run_jax, args.repeats)}
            (s_n, x_n), (s_c, x_c) = rk4_rollout_numba(p, q, dt), fused(lib, qT, c, dt)
            rel_s, abs_x = float(np.max(np.abs(s_c - s_n) / np.abs(s_n))), float(np.max(np.abs(x_c - x_n)))
            checks.append(f"{precision}: C against numba, sum of squared heave acceleration max rel. diff "
                          f"{rel_s:.1e}, final state max abs. diff {abs_x:.1e}")
            run.check(f"{precision}: C vs numba, sum of squared heave acceleration (max rel)", rel_s,
                      1e-12 if precision == "float64" else None)
            run.check(f"{precision}: C vs numba, final state (max abs)", abs_x)
            vs = args.batch * args.seconds
            for name, sec in t.items():
                rows.append({"precision": precision, "implementation": name, "seconds": sec,
                             "vehicle_s_per_s": vs / sec, "x_numba": t["numba"] / sec})
                if name != "numba":
                    run.figure(f"{name} {precision}", vs / sec, "vehicle-s/s", f"numba prange {precision}",
                               vs / t["numba"], summary=True, precision=precision, steady_s=sec)
            print(", ".join(f"{precision} {n} {vs / s:,.0f} veh-s/s ({t['numba'] / s:.2f}x numba)"
                            for n, s in t.items()), flush=True)
    for line in checks:
        print(line)
    gcc = subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    run.options["gcc"] = gcc
    print("\n".join([
        f"`python3 -m benchmarks fused`: {args.batch} cars x {args.seconds:g} s, dt = 1 ms, passive car, the "
        f"`peers.py` road, one process; best of {args.repeats} calls. *C SIMD* = `fused_peer.c` (batch last, a tile "
        f"of {TILE} cars in the SIMD lanes, {os.environ['OMP_NUM_THREADS']} OpenMP threads, {gcc}, `-O3 -march=native "
        f"-fopenmp -fno-math-errno`); *jaxsusp* = `simulate_metrics(..., weighted=False, bands=())` "
        f"(the default engine: the library's native kernel, `jaxsusp.native`, for the passive car; RK4 plus the "
        f"streaming RMS/peak/lift/divergence statistics and the call's input checks: more work than the peers).",
        "",
        md_table(["precision", "implementation", "s", "vehicle-s/s", "x numba"],
                 [[r["precision"], r["implementation"], f"{r['seconds']:.3f}", f"{r['vehicle_s_per_s']:,.0f}",
                   f"{r['x_numba']:.2f}"] for r in rows]),
        "",
        *[f"- {line}" for line in checks]]))
    return run.finish(args.results_dir)
