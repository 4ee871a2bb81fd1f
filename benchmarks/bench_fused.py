#!/usr/bin/env python3
"""How fast a fused C kernel runs the passive rollout, against numba and jaxsusp (issue 2's target).

Issue 2 asks for the passive rollout at 3x a numba ``prange`` peer in float32 and ahead of it in
float64; ``bench_rollout.py`` measures it (the XLA engine ran at 0.4-0.7x; the library's own native kernel,
:mod:`jaxsusp.native`, since 2026-12-17 at 3.8x / 2.1x). This script measures, in one process
and on the same roads (1024 cars x 10 s, dt = 1 ms, the RK4 and road convention of ``peers.py``):

* ``numba``: ``peers.rk4_rollout_numba`` (one car per ``prange`` iteration, its 14 states in scalars);
* ``C SIMD``: ``fused_peer.c``, the same arithmetic with the batch last and a tile of 64 cars in the
  SIMD lanes of one ``omp simd`` loop (a car's states stay in registers through the four stages),
  compiled here with ``gcc -O3 -march=native -fopenmp -fno-math-errno`` (no fast-math) and called
  through ctypes, OpenMP threads = cores;
* ``jaxsusp``: ``simulate_metrics(car, passive(), q, dt, weighted=False, bands=())`` (the
  ``kernel`` variant of ``bench_rollout.py``, on the default engine: the native kernel), one XLA
  host device per core.

It prints vehicle-seconds per wall-second (best of ``--repeats`` calls after a warm-up) and the
ratios to numba, checks that C and numba agree (sum of squared heave acceleration and final
state), and writes the table between ``<!-- bench_fused:begin -->`` and ``<!-- bench_fused:end -->``
in ``benchmarks/RESULTS.md``: the default run does, a run with any other option only prints unless
``--out FILE`` is given (as the other benchmarks; ``--out ''`` prints only).
Needs gcc with OpenMP and numba (the ``bench`` extra); about 1 minute on 2 cores.

    python3 benchmarks/bench_fused.py [--batch 1024] [--seconds 10] [--repeats 3] [--out '']
"""
from __future__ import annotations

import argparse
import ctypes
import datetime
import os
import shutil
import subprocess
import sys
import tempfile
import time

N_CORES = os.cpu_count() or 1
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={N_CORES}")
os.environ.setdefault("OMP_NUM_THREADS", str(N_CORES))

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from bench_gradient import versions  # noqa: E402
from bench_rollout import machine_info, md_table  # noqa: E402
from peers import PAPER, _constants, params_tuple, rk4_rollout_numba  # noqa: E402

BEGIN, END = "<!-- bench_fused:begin -->", "<!-- bench_fused:end -->"
TILE = 64


def build(workdir: str) -> ctypes.CDLL:
    """Compile fused_peer.c into ``workdir`` and load it."""
    if shutil.which("gcc") is None:
        raise SystemExit("bench_fused.py needs gcc (with OpenMP) to build fused_peer.c")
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


def best_of(fn, repeats: int) -> float:
    fn()                                          # warm-up (compiles the JAX program)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


DEFAULTS = dict(batch=1024, seconds=10.0, repeats=3)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=DEFAULTS["batch"], help="cars (a multiple of 64)")
    ap.add_argument("--seconds", type=float, default=DEFAULTS["seconds"], help="simulated seconds per car")
    ap.add_argument("--repeats", type=int, default=DEFAULTS["repeats"], help="timed calls (best of)")
    ap.add_argument("--out", default=None, help="file to write the section into ('' prints only)")
    args = ap.parse_args(argv)
    if args.out is None:
        default = all(getattr(args, k) == v for k, v in DEFAULTS.items())
        args.out = os.path.join("benchmarks", "RESULTS.md") if default else ""
    return args


def main(argv=None):
    args = parse_args(argv)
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
            checks.append(f"{precision}: C against numba, sum of squared heave acceleration max rel. diff "
                          f"{float(np.max(np.abs(s_c - s_n) / np.abs(s_n))):.1e}, final state max abs. diff "
                          f"{float(np.max(np.abs(x_c - x_n))):.1e}")
            vs = args.batch * args.seconds
            for name, sec in t.items():
                rows.append({"precision": precision, "implementation": name, "seconds": sec,
                             "vehicle_s_per_s": vs / sec, "x_numba": t["numba"] / sec})
            print(", ".join(f"{precision} {n} {vs / s:,.0f} veh-s/s ({t['numba'] / s:.2f}x numba)"
                            for n, s in t.items()), flush=True)
    for line in checks:
        print(line)
    info, ver = machine_info(), versions()
    try:
        import numba
        ver["numba"] = numba.__version__
    except ImportError:
        pass
    gcc = subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    text = "\n".join([
        BEGIN,
        f"## Fused native kernel: the ceiling for the rollout target ({datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC)",
        "",
        f"`python3 benchmarks/bench_fused.py`: {args.batch} cars x {args.seconds:g} s, dt = 1 ms, passive car, the "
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
        *[f"- {line}" for line in checks],
        f"- machine: {info.get('cpu')} ({info.get('simd')}), {info.get('logical_cpus')} logical CPUs; versions: "
        + ", ".join(f"{k} {v}" for k, v in ver.items()),
        END,
    ])
    print(text)
    if args.out:
        old = open(args.out).read() if os.path.exists(args.out) else "# Benchmark results\n"
        if BEGIN in old and END in old:
            new = old[:old.index(BEGIN)] + text + old[old.index(END) + len(END):]
        else:
            new = old.rstrip("\n") + "\n\n" + text + "\n"
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:
            f.write(new)
        os.replace(tmp, args.out)          # atomic: a stop never leaves half a file
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
