"""``python3 -m benchmarks <subcommand> [options]``: every benchmark of jaxsusp, from the repository root.

Each measuring subcommand writes ``benchmarks/results/<benchmark>-<UTC stamp>.json`` (``--results-dir``);
``report`` renders ``benchmarks/RESULTS.md`` from the latest result of each; ``all`` runs the set below,
each in its own process, then ``report``. ``python3 -m benchmarks <subcommand> --help`` lists its options.
"""
from __future__ import annotations

import importlib
import os
import subprocess
import sys
import time

# subcommand -> (module, one line); the modules import jax only inside their main()
SUBCOMMANDS = {
    "rollout": ("rollout", "passive rollout: simulate_metrics (native kernel, XLA engine) vs numba prange / NumPy"),
    "pipeline": ("pipeline", "sweep pipeline (roads in the rollout + RK4 + metrics), 4 controllers, vs numba / "
                             "NumPy / scipy; PSMC vs passive; scaling, FLOP/s vs peaks, memory"),
    "gradient": ("gradient", "tuning gradient (reverse, forward mode) vs the forward rollout; memory"),
    "policy": ("policy", "learned policy: its tuning gradient step vs its forward rollout (XLA engine)"),
    "fused": ("fused", "C peer fused_peer.c (batch in SIMD lanes) and simulate_metrics vs numba (needs gcc)"),
    "psmc-parts": ("psmc_parts", "PSMC parts of the native kernel timed alone vs its RK4 step (needs g++)"),
    "peers": ("peers", "the peers alone: numba prange vs vectorised NumPy"),
    "gpu": ("gpu", "XLA engine throughput at 1e4-1e6 cars (accelerator), PSMC vs passive; see gpu.sh"),
    "report": ("report", "write RESULTS.md from the latest JSON result of each benchmark"),
}

# what ``all`` runs: each benchmark's central figures, about 10 minutes on 2 cores (``--quick``: ~3 minutes);
# each subcommand alone, without options, runs its full default
ALL = [
    ("peers", []),
    ("rollout", ["--batch", "1024", "--no-analysis", "--no-single-device"]),
    ("pipeline", ["--no-scaling", "--no-memory", "--paired-repeats", "10"]),
    ("gradient", ["--no-scaling", "--no-memory", "--problems", "passive-1", "psmc-4", "--precisions", "float64"]),
    ("fused", []),
    ("psmc-parts", []),
]
QUICK_ALL = [(name, []) for name, _ in ALL]


def usage() -> str:
    lines = [__doc__.strip(), "", "subcommands:"]
    lines += [f"  {name:<11} {desc}" for name, (_, desc) in SUBCOMMANDS.items()]
    lines += [f"  {'all':<11} run {', '.join(n for n, _ in ALL)} (each in its own process), then report;",
              f"  {'':<11} options: --quick, --results-dir DIR (its report: DIR/RESULTS.md), --keep-going"]
    return "\n".join(lines)


def run_all(argv) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python3 -m benchmarks all", description="every benchmark, then report")
    ap.add_argument("--quick", action="store_true", help="each benchmark's --quick run")
    ap.add_argument("--results-dir", default=None, help="folder of the JSON results (default benchmarks/results)")
    ap.add_argument("--keep-going", action="store_true", help="go on after a benchmark fails")
    a = ap.parse_args(argv)
    common = (["--quick"] if a.quick else []) + (["--results-dir", a.results_dir] if a.results_dir else [])
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    status = 0
    for name, extra in (QUICK_ALL if a.quick else ALL):
        cmd = [sys.executable, "-m", "benchmarks", name, *extra, *common]
        print(f"== {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, cwd=root).returncode
        print(f"== {name}: exit {rc}, {time.perf_counter() - t0:.0f} s", flush=True)
        if rc:
            status = rc
            if not a.keep_going:
                return rc
    report = importlib.import_module("benchmarks.report")
    # results elsewhere: their report beside them, the tracked RESULTS.md untouched
    rargs = ["--results-dir", a.results_dir, "--out", os.path.join(a.results_dir, "RESULTS.md")] if a.results_dir else []
    return report.main(rargs) or status


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name == "all":
        return run_all(rest)
    if name not in SUBCOMMANDS:
        print(f"unknown subcommand {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(f"benchmarks.{SUBCOMMANDS[name][0]}")
    except ModuleNotFoundError as e:       # numba (the peers) or scipy: the bench extra
        print(f"the {name} benchmark needs {e.name}: pip install -e '.[bench]'", file=sys.stderr)
        return 2
    return module.main(rest) or 0


if __name__ == "__main__":
    sys.exit(main())
