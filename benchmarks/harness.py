"""What every benchmark shares: timing loop, machine and version capture, peer pairing, the JSON result.

Imports no jax at module level: the benchmarks set ``XLA_FLAGS`` (the host device count) before jax is
imported, and :func:`set_device_count` refuses to run after.

A run is a :class:`Run`: it records the command line, the date, the load of the machine, and every figure
with the peer it is compared against (:meth:`Run.figure`: value, peer value, ratio = value / peer value in
the same unit, both measured in the same run) and every agreement check (:meth:`Run.check`); :meth:`Run.save`
adds the machine, the versions and the git commit and writes ``<results-dir>/<benchmark>-<UTC stamp>.json``
atomically. ``python3 -m benchmarks report`` renders the latest of each benchmark into ``RESULTS.md``.
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import shlex
import shutil
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS_DIR = os.path.join(HERE, "results")
SCHEMA = 1
NOISY = 0.15          # CPUs used by other processes on average above which a run is flagged noisy


# ---------------------------------------------------------------------------------------------
# arguments and environment
# ---------------------------------------------------------------------------------------------
def add_common(ap: argparse.ArgumentParser, quick_help: str = "smoke run: tiny problem, seconds") -> None:
    """The options every benchmark takes."""
    ap.add_argument("--quick", action="store_true", help=quick_help)
    ap.add_argument("--results-dir", default=RESULTS_DIR,
                    help="folder of the JSON result (default benchmarks/results; '' writes none)")


def fill_defaults(args, default: dict, quick: dict, extra_custom: bool = False) -> str:
    """Set the options left at None to their default (``quick``'s for a --quick run); returns the run's kind:
    ``quick``, ``custom`` (an option given off its default, or ``extra_custom``) or ``default``."""
    custom = extra_custom or any(getattr(args, k) not in (None, v) for k, v in default.items())
    kind = "quick" if args.quick else ("custom" if custom else "default")
    for k, v in (quick if args.quick else default).items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    args.kind = kind
    return kind


def set_device_count(n: int) -> None:
    """Ask XLA for ``n`` host devices; must run before jax is imported."""
    if "jax" in sys.modules:
        raise RuntimeError("jax was imported before the device count was set")
    flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "", os.environ.get("XLA_FLAGS", ""))
    os.environ["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={n}").strip()


def child_command(benchmark: str, argv) -> list:
    """The command line that runs ``python3 -m benchmarks <benchmark> argv`` from the repository root."""
    return [sys.executable, "-m", "benchmarks", benchmark, *argv]


def child_env() -> dict:
    """The environment of a child benchmark process: this one's, without the parent's device count."""
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


# ---------------------------------------------------------------------------------------------
# timing
# ---------------------------------------------------------------------------------------------
def timed(fn, repeats: int):
    """(list of wall times, last result) of ``repeats`` calls of ``fn()``."""
    ts, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return ts, out


def best_of(fn, repeats: int, warmup: bool = True) -> float:
    """Min wall time of ``repeats`` calls, after one untimed call (compilation) when ``warmup``."""
    if warmup:
        fn()
    return min(timed(fn, repeats)[0])


def first_and_steady(fn, repeats: int) -> dict:
    """Time the first call (compile + run) and ``repeats`` more: first, steady (min), compile, median."""
    t0 = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t0
    ts, out = timed(fn, repeats)
    steady = min(ts)
    return dict(first=first, compile=max(first - steady, 0.0), steady=steady, median=statistics.median(ts),
                times=ts, out=out)


def interleaved(calls: dict, rounds: int, long: float | None = None):
    """({name: wall times}, {name: last result}) of ``rounds`` rounds of one call of each function in turn,
    so that a drift of the machine's speed moves them alike and leaves their ratios alone; a function whose
    call took more than ``long`` seconds is not called again."""
    ts, out = {k: [] for k in calls}, {}
    for _ in range(rounds):
        for k, fn in calls.items():
            if long is not None and ts[k] and ts[k][-1] > long:
                continue
            t0 = time.perf_counter()
            out[k] = fn()
            ts[k].append(time.perf_counter() - t0)
    return ts, out


def rel_err(a, b) -> float:
    import numpy as np
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def cpu_counters():
    """(busy CPU seconds of the whole machine, CPU seconds of this process and its children)."""
    try:
        with open("/proc/stat") as fh:
            vals = [int(v) for v in fh.readline().split()[1:9]]
        busy = (sum(vals) - vals[3] - vals[4]) / os.sysconf("SC_CLK_TCK")   # minus idle, iowait
    except (OSError, ValueError):
        busy = float("nan")
    t = os.times()
    return busy, t.user + t.system + t.children_user + t.children_system


def loadavg():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return [None] * 3


# ---------------------------------------------------------------------------------------------
# formatting (console output of the benchmarks)
# ---------------------------------------------------------------------------------------------
def fmt_s(x):
    return "" if x is None else (f"{x:.3f}" if x < 10 else f"{x:.1f}")


def md_table(headers, rows) -> str:
    out = ["| " + " | ".join(str(h) for h in headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------
# machine, versions, commit
# ---------------------------------------------------------------------------------------------
def _read(path):
    with open(path) as fh:
        return fh.read()


def accelerators() -> list:
    """The accelerators of this machine: jax's non-CPU devices where jax is imported, else nvidia-smi's list."""
    out = []
    jax = sys.modules.get("jax")
    if jax is not None:
        try:
            out = [f"{d.platform}: {getattr(d, 'device_kind', '?')}" for d in jax.devices() if d.platform != "cpu"]
        except Exception:         # noqa: BLE001 - a broken backend must not lose the result
            out = []
    if not out and shutil.which("nvidia-smi"):
        try:
            p = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20)
            out = [s.strip() for s in p.stdout.splitlines() if s.strip()]
        except (OSError, subprocess.SubprocessError):
            pass
    return out


def machine() -> dict:
    info = {"cpu": platform.processor() or platform.machine()}
    try:
        cpu = _read("/proc/cpuinfo")
        m = re.search(r"^model name\s*:\s*(.*)$", cpu, re.M)
        if m:
            info["cpu"] = m.group(1).strip()
        flags = re.search(r"^flags\s*:\s*(.*)$", cpu, re.M)
        fl = set(flags.group(1).split()) if flags else set()
        info["simd"] = " ".join(f for f in ("avx2", "fma", "avx512f", "avx512_fp16") if f in fl)
        phys = set(re.findall(r"physical id\s*:\s*(\d+).*?core id\s*:\s*(\d+)", cpu, re.S))
        info["physical_cores"] = len(phys) or None
        info["virtualised"] = "hypervisor" in fl
    except OSError:
        pass
    info["logical_cpus"] = os.cpu_count()
    try:
        base = "/sys/devices/system/cpu/cpu0/cache"
        caches = []
        for d in sorted(os.listdir(base)):
            if d.startswith("index") and _read(os.path.join(base, d, "type")).strip() != "Instruction":
                caches.append(f"L{_read(os.path.join(base, d, 'level')).strip()} "
                              f"{_read(os.path.join(base, d, 'size')).strip()}")
        info["caches"] = ", ".join(caches)
    except OSError:
        info["caches"] = None
    try:
        kb = int(re.search(r"MemTotal:\s*(\d+)", _read("/proc/meminfo")).group(1))
        info["memory_gib"] = round(kb / 2**20, 1)
    except (OSError, AttributeError):
        info["memory_gib"] = None
    info["accelerators"] = accelerators()
    info["platform"] = platform.platform()
    return info


def versions() -> dict:
    from importlib import metadata
    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "numpy", "numba", "scipy", "optax", "jaxsusp"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    for plugin in ("jax-cuda12-plugin", "jax-cuda13-plugin"):
        try:
            out[plugin] = metadata.version(plugin)
        except metadata.PackageNotFoundError:
            pass
    return out


def git() -> dict:
    def run(*cmd):
        return subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True, timeout=20).stdout.strip()
    try:
        commit = run("rev-parse", "HEAD")
        dirty = bool(run("status", "--porcelain", "--untracked-files=no"))
        return {"commit": commit or None, "dirty": dirty if commit else None}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


# ---------------------------------------------------------------------------------------------
# a run and its JSON result
# ---------------------------------------------------------------------------------------------
class Run:
    """One benchmark run: its figures (each paired with a peer), checks, options and the JSON result."""

    def __init__(self, benchmark: str, argv, kind: str = "default", options: dict | None = None):
        self.benchmark, self.kind = benchmark, kind
        self.argv = list(sys.argv[1:] if argv is None else argv)
        self.command = "python3 -m benchmarks " + " ".join(shlex.quote(a) for a in [benchmark, *self.argv])
        self.started = datetime.datetime.now(datetime.timezone.utc)
        self.t0, self.cpu0, self.load0 = time.perf_counter(), cpu_counters(), loadavg()
        self.options = dict(options or {})
        self.figures, self.checks, self.notes, self.extra = [], [], [], {}

    def figure(self, name: str, value, unit: str, peer: str | None = None, peer_value=None,
               summary: bool = False, **config) -> dict:
        """Record a figure measured in this run and, where it has one, its peer (same unit, same run).

        ``ratio = value / peer_value``; for a throughput above 1 means faster than the peer, for a time
        or a memory above 1 means more than the peer. ``summary`` figures go into RESULTS.md.
        """
        f = {"name": name, "value": None if value is None else float(value), "unit": unit}
        if peer is not None:
            f["peer"] = peer
            f["peer_value"] = None if peer_value is None else float(peer_value)
            f["ratio"] = (float(value) / float(peer_value)
                          if value is not None and peer_value not in (None, 0) else None)
        if summary:
            f["summary"] = True
        if config:
            f["config"] = config
        self.figures.append(f)
        return f

    def check(self, name: str, value, tolerance=None) -> bool:
        """An agreement check (relative difference or count); it fails when above ``tolerance``."""
        ok = None if tolerance is None else bool(float(value) <= tolerance)
        self.checks.append({"name": name, "value": float(value), "tolerance": tolerance, "ok": ok})
        return ok is not False

    def failed(self) -> list:
        return [c for c in self.checks if c["ok"] is False]

    def result(self) -> dict:
        wall = time.perf_counter() - self.t0
        cpu1 = cpu_counters()
        others = max(0.0, ((cpu1[0] - self.cpu0[0]) - (cpu1[1] - self.cpu0[1])) / wall) if wall > 0 else None
        return {
            "schema": SCHEMA, "benchmark": self.benchmark, "kind": self.kind, "source": "measured",
            "date": self.started.strftime("%Y-%m-%dT%H:%M:%SZ"), "command": self.command,
            "options": self.options, "machine": machine(), "versions": versions(), "git": git(),
            "environment": {k: os.environ[k] for k in ("XLA_FLAGS", "OMP_NUM_THREADS", "NUMBA_NUM_THREADS",
                                                       "JAX_PLATFORMS") if k in os.environ},
            "load": {"start": self.load0, "end": loadavg(),
                     "other_cpus": None if others != others else others,   # nan -> None
                     "noisy": bool(others is not None and others == others and others > NOISY)},
            "wall_s": wall, "figures": self.figures, "checks": self.checks, "notes": self.notes, **self.extra,
        }

    def save(self, results_dir: str | None) -> str | None:
        """Write the JSON result atomically; returns its path (None when ``results_dir`` is '')."""
        res = self.result()
        if not results_dir:
            return None
        from jaxsusp.io import write_json_atomic
        path = getattr(self, "path", None)
        if path is None or os.path.dirname(path) != os.path.abspath(results_dir):
            os.makedirs(results_dir, exist_ok=True)
            stamp = self.started.strftime("%Y%m%dT%H%M%SZ")
            path = os.path.join(os.path.abspath(results_dir), f"{self.benchmark}-{stamp}.json")
            n = 1
            while os.path.exists(path):          # two runs in one second: keep both
                n += 1
                path = os.path.join(os.path.abspath(results_dir), f"{self.benchmark}-{stamp}-{n}.json")
            self.path = path                     # a later save (a partial result completed) rewrites this file
        write_json_atomic(path, res)
        rel = os.path.relpath(path)
        print(f"result: {path if rel.startswith(os.pardir) else rel}", flush=True)
        return path

    def finish(self, results_dir: str | None) -> int:
        """Print the summary figures and failed checks, save the result; the exit status (1 on a failed check)."""
        for f in self.figures:
            if f.get("summary"):
                ratio = f"  = {f['ratio']:.3g} x {f['peer']}" if f.get("ratio") is not None else ""
                print(f"  {f['name']}: {f['value']:.4g} {f['unit']}{ratio}")
        self.save(results_dir)
        bad = self.failed()
        if bad:
            print("CHECK FAILED:", bad, file=sys.stderr)
            return 1
        return 0
