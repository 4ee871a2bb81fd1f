"""``python3 -m benchmarks report``: RESULTS.md from the latest JSON result of each benchmark.

For each benchmark the latest run that is not a ``--quick`` one is shown (the latest quick run where there is
no other), as one short table of its summary figures, each against the peer it was measured with in the same
run, with the machine, commit and date of the run and the command that measures it again. The file is kept
under :data:`MAX_BYTES` by showing fewer rows per table (every figure stays in its JSON file).
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys

from .harness import HERE, RESULTS_DIR

MAX_BYTES = 10 * 1024
OUT = os.path.join(HERE, "RESULTS.md")

# benchmark -> (what it measures, its peers)
ABOUT = {
    "rollout": "passive rollout, `simulate_metrics` on the native kernel (`kernel`) and the XLA engine (`kernel-xla`), "
               "same ISO 8608 roads; peer: the numba `prange` RK4 of the same precision and batch.",
    "pipeline": "the sweep pipeline (roads drawn in the rollout, RK4, every streaming metric) per controller; peers: "
                "numba `prange` (passive, roads pre-generated) and, for PSMC, passive timed interleaved with it.",
    "gradient": "a tuning gradient step (reverse mode on the native adjoint and on the XLA engine) and the XLA "
                "engine's forward; peer: the forward rollout of the same problem and batch (default engine).",
    "fused": "the C peer `fused_peer.c` (64 cars in SIMD lanes) and `simulate_metrics` (native kernel); peer: numba "
             "`prange`, same road.",
    "psmc-parts": "the PSMC law's parts in the native kernel on one tile; peer: the passive RK4 step of the same "
                  "build (with `--against REV`: the revision's parts).",
    "peers": "vectorised NumPy RK4; peer: numba `prange`, same synthetic road.",
    "policy": "the learned policy's tuning gradient step (reverse mode, XLA engine) and the passive damper's on the "
              "same engine; peer: the forward rollout of the same problem and batch.",
    "gpu": "the XLA engine's `simulate_metrics` throughput at 1e4-1e6 cars, roads streamed in the rollout; peer: "
           "passive (PSMC's figures) or the smallest batch (passive's); run by `benchmarks/gpu.sh` on an accelerator.",
}
ORDER = list(ABOUT)


def load(results_dir: str) -> dict:
    """{benchmark: [results, oldest first]} of the readable JSON files in ``results_dir``."""
    out = {}
    for path in sorted(glob.glob(os.path.join(results_dir, "*.json"))):
        try:
            with open(path) as fh:
                res = json.load(fh)
            name = res["benchmark"]
            res["_file"] = os.path.basename(path)
        except (OSError, ValueError, KeyError, TypeError) as e:
            print(f"skipped {path}: {e}", file=sys.stderr)
            continue
        out.setdefault(name, []).append(res)
    for runs in out.values():
        runs.sort(key=lambda r: (r.get("date", ""), r["_file"]))
    return out


def latest(runs: list) -> dict | None:
    full = [r for r in runs if r.get("kind") != "quick"]
    return (full or runs or [None])[-1]


def _num(x) -> str:
    if x is None:
        return ""
    ax = abs(x)
    if ax >= 1e5:
        return f"{x:,.0f}"
    if ax >= 100:
        return f"{x:.0f}"
    if ax >= 1 or ax == 0:
        return f"{x:.3g}"
    return f"{x:.3g}"


def _ratio(x) -> str:
    return "" if x is None else (f"**{x:.2f}**" if 0.01 <= abs(x) < 100 else f"**{x:.2g}**")


def run_line(res: dict) -> str:
    m, v, g = res.get("machine", {}), res.get("versions", {}), res.get("git", {})
    commit = (g.get("commit") or "?")[:10] + (" (uncommitted changes)" if g.get("dirty") else "")
    acc = m.get("accelerators") or []
    machine = (f"{m.get('cpu', '?')}, {m.get('logical_cpus', '?')} logical CPUs, {m.get('memory_gib', '?')} GiB"
               + (f", {'; '.join(acc)}" if acc else ""))
    vers = ", ".join(f"{k} {v[k]}" for k in ("jax", "jaxlib", "numpy", "numba") if v.get(k))
    load = res.get("load", {})
    noisy = (f"; **noisy machine**: others used {load['other_cpus']:.2f} CPUs" if load.get("noisy")
             and load.get("other_cpus") is not None else "")
    src = f"; {res['source']}" if res.get("source") not in (None, "measured") else ""
    return (f"{res.get('kind', '?')} run of {res.get('date', '?')}, commit {commit}; {machine}; {vers}"
            f"{noisy}{src}.")


def section(name: str, runs: list, max_rows: int) -> str:
    L = [f"## {name}", "", ABOUT.get(name, ""), ""]
    res = latest(runs)
    if res is None:
        L += [f"No recorded run - run `python3 -m benchmarks {name}`.", ""]
        return "\n".join(L)
    figs = res.get("figures", [])
    shown = [f for f in figs if f.get("summary")] or figs
    more = max(0, len(shown) - max_rows)
    L += [run_line(res), ""]
    if shown:
        L += ["| figure | value | unit | peer (same run) | peer value | ratio |", "|---|---:|---|---|---:|---:|"]
        for f in shown[:max_rows]:
            L.append(f"| {f['name']} | {_num(f.get('value'))} | {f.get('unit', '')} | {f.get('peer', '')} | "
                     f"{_num(f.get('peer_value'))} | {_ratio(f.get('ratio'))} |")
        L.append("")
    if res.get("skipped"):
        L += [f"Skipped (over the time budget): {'; '.join(res['skipped'])}.", ""]
    checks = res.get("checks", [])
    failed = [c["name"] for c in checks if c.get("ok") is False]
    tail = f"{len(figs)} figures" + (f" ({more} more summary rows)" if more else "") + f" and {len(checks)} checks"
    tail += f" ({len(failed)} failed: {'; '.join(failed)})" if failed else (" (all passed)" if checks else "")
    cmd = res.get("command") or ""
    again = (f"Measured by `{cmd}`." if cmd.startswith("python3 -m benchmarks ") else
             f"Measured by `{cmd}` (the script of the time); measure again: `python3 -m benchmarks {name}`.")
    L += [f"{tail} in `results/{res['_file']}`. {again}", ""]
    return "\n".join(L)


def render(results: dict, max_rows: int) -> str:
    head = ["# Benchmark results", "",
            "Generated by `python3 -m benchmarks report` from `benchmarks/results/*.json`: do not edit by hand. "
            "Each table is the latest run of a benchmark (quick runs only where there is no other). *ratio* = "
            "value / peer value, both measured in the same run on the same machine: above 1 is faster for a "
            "throughput, slower (or more) for a time (or a memory). Compare ratios between runs, not absolute "
            "figures. How to run each benchmark: `benchmarks/README.md`; the earlier lab notebook: "
            "`git log -p -- benchmarks/RESULTS.md`.", ""]
    names = ORDER + sorted(set(results) - set(ORDER))
    return "\n".join(head + [section(n, results.get(n, []), max_rows) for n in names]).rstrip() + "\n"


def write(results_dir: str = RESULTS_DIR, out: str = OUT) -> str:
    results = load(results_dir) if os.path.isdir(results_dir) else {}
    for max_rows in (14, 10, 8, 6, 4, 3, 2, 1, 0):
        text = render(results, max_rows)
        if len(text.encode()) <= MAX_BYTES:
            break
    else:
        raise RuntimeError(f"RESULTS.md would exceed {MAX_BYTES} bytes even without tables")
    from jaxsusp.io import write_text_atomic
    write_text_atomic(out, text)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m benchmarks report", description=__doc__.split("\n\n")[0])
    ap.add_argument("--results-dir", default=RESULTS_DIR, help="folder of the JSON results (benchmarks/results)")
    ap.add_argument("--out", default=None, help="the markdown file (default benchmarks/RESULTS.md)")
    a = ap.parse_args(argv)
    out = a.out or OUT
    text = write(a.results_dir, out)
    print(f"wrote {out} ({len(text.encode())} bytes)")
    return 0
