"""Cost of a tuning gradient: time against the forward rollout, forward vs reverse mode, memory.

What is timed is what one :class:`jaxsusp.tune.Tuner` step compiles and runs (except that the
Tuner passes the loss weights as arguments, here they are constants of the program): the library's
``jit`` (:mod:`jaxsusp._compile`: ``jax.jit``, in float64 with its XLA:CPU options) of
``tune.gradient(problem, raw, stream, scale, mode)`` (value and gradient of the tuning loss; roads
generated inside the rollout by :func:`jaxsusp.road.iso8608_stream`, class C, 20 m/s, RK4 at
dt = 1 ms, ``warmup = 2 s``, the batch sharded over all host devices, made with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` before jax is imported), against ``jax.jit``
of the loss value alone (``tune.loss_and_metrics(...)[0]``, the forward rollout of the same batch,
same roads). Reverse mode is ``jax.value_and_grad`` through the library's checkpointed scan
(``checkpoint_every = 200`` control periods per chunk, every control period rematerialised as
well); forward mode is the library's vmapped ``jvp`` (one tangent per tuned scalar beside one primal pass, no stored
trajectory). Each program is compiled ahead of time (``jit(...).lower(...).compile()``, timed as
*compile*); *steady* is the min of ``--repeats`` calls of the compiled program (a single call when
one takes longer than ``--long`` seconds), the programs of one problem called in turn.

1. **Gradient step vs forward rollout**, 256 roads x 10 s, float64 and float32 (float32: a
   separate process with ``jax_enable_x64`` off, so everything, roads included, is float32):
   the passive-damper problem (``vehicle.c1``, 1 scalar) and PSMC with 4 (``k1, T``) and 16
   (``k1, k0, Q, R, eta``) tuned scalars, reverse and forward mode; ratio gradient / forward.
   Target: a gradient step at most 5x the forward rollout for up to 16 parameters (best mode).
2. **Forward vs reverse mode against the number of parameters**, PSMC with 4, 16 and 64
   (``centres, widths, k1, T`` = 30 + 30 + 3 + 1) tuned scalars at 64 roads x 10 s, float64.
3. **Peak memory** of the reverse-mode gradient (PSMC, 16 scalars, float64) with
   ``checkpoint_every = 200`` and without checkpointing (``dataclasses.replace(problem,
   checkpoint_every=None)``): peak RSS (``VmHWM``, and ``ru_maxrss`` from ``os.wait4``) of a fresh
   subprocess running one compiled call, minus that of the same subprocess running the forward
   pass only. 1024 roads x 10 s with checkpointing; without it the gradient of 1024 roads needs
   tens of GB, so it is measured at ``--nockpt-batches`` roads and scaled linearly in the batch
   (every stored per-step residual is per road). Also shown: XLA's own temp-buffer size of each
   compiled program (``memory_analysis()``, summed over devices). Target: under 1 GB extra for
   1024 roads x 10 s.

Usage::

    python3 -m benchmarks gradient             # the default run (~8 min on 2 cores)
    python3 -m benchmarks gradient --quick     # smoke run (~3 min: 2 s roads, small batches)
    python3 -m benchmarks gradient --no-memory --precisions float64

Prints the tables; every run writes its figures (each gradient against the forward rollout of the same
batch, same process; each memory figure against the forward-only child) to
``benchmarks/results/gradient-<stamp>.json`` (``--results-dir``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time

from . import harness
from .harness import ROOT, loadavg, md_table, set_device_count

TARGET_RATIO = 5.0          # gradient step / forward rollout, up to 16 parameters
TARGET_EXTRA_GB = 1.0       # extra memory of the gradient, 1024 roads x 10 s
#: the tuned parameter sets: label -> (family, names); sizes checked at run time
PROBLEMS = {
    "passive-1": ("passive", ("vehicle.c1",)),
    "psmc-4": ("psmc", ("k1", "T")),
    "psmc-16": ("psmc", ("k1", "k0", "Q", "R", "eta")),
    "psmc-64": ("psmc", ("centres", "widths", "k1", "T")),
}
MODES = ("reverse", "forward")


# ---------------------------------------------------------------------------------------------
# arguments
# ---------------------------------------------------------------------------------------------
def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python3 -m benchmarks gradient", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    harness.add_common(ap, "smoke run: 2 s roads, batches 64 / 16 / 256, float64 only")
    ap.add_argument("--duration", type=float, default=None, help="seconds per road (default 10; quick 2)")
    ap.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s] (default 1e-3)")
    ap.add_argument("--warmup", type=float, default=None, help="dropped from the metrics [s] (default 2; quick 0.5)")
    ap.add_argument("--checkpoint-every", type=int, default=200, help="control periods per checkpointed chunk (200, the tuning default; 0: no chunks, every period carry stored)")
    ap.add_argument("--batch", type=int, default=None, help="item 1 roads per gradient (default 256; quick 64)")
    ap.add_argument("--problems", nargs="+", default=["passive-1", "psmc-4", "psmc-16"], choices=list(PROBLEMS),
                    help="item 1 problems (default passive-1 psmc-4 psmc-16)")
    ap.add_argument("--precisions", nargs="+", default=None, choices=["float64", "float32"],
                    help="item 1 precisions (default float64 float32; quick float64)")
    ap.add_argument("--scaling-batch", type=int, default=None, help="item 2 roads (default 64; quick 16)")
    ap.add_argument("--scaling-problems", nargs="+", default=["psmc-4", "psmc-16", "psmc-64"],
                    choices=list(PROBLEMS), help="item 2 problems (default psmc-4 psmc-16 psmc-64)")
    ap.add_argument("--no-scaling", action="store_true", help="skip item 2")
    ap.add_argument("--memory-problem", default="psmc-16", choices=list(PROBLEMS), help="item 3 problem (psmc-16)")
    ap.add_argument("--memory-batch", type=int, default=None, help="item 3 roads with checkpointing (1024; quick 256)")
    ap.add_argument("--nockpt-batches", type=int, nargs="+", default=None,
                    help="item 3 roads without checkpointing (default 32 64; quick 16)")
    ap.add_argument("--no-memory", action="store_true", help="skip item 3")
    ap.add_argument("--repeats", type=int, default=4, help="timed calls per figure, min reported (default 4)")
    ap.add_argument("--long", type=float, default=12.0,
                    help="a figure whose first timed call exceeds this many seconds is timed once (default 12)")
    ap.add_argument("--n-val", type=int, default=16, help="held-out roads of the passive reference (16)")
    ap.add_argument("--devices", type=int, default=os.cpu_count(), help="host devices (default os.cpu_count())")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)       # internal: timing | memory
    ap.add_argument("--json", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)        # memory child: grad | fwd
    ap.add_argument("--mem-batch", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--mem-ckpt", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--items", default="1,2", help=argparse.SUPPRESS)
    ap.add_argument("--precision", default="float64", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    custom = any(getattr(a, k) is not None for k in ("duration", "warmup", "batch", "precisions", "scaling_batch",
                                                      "memory_batch", "nockpt_batches"))
    custom |= a.dt != 1e-3 or a.checkpoint_every != 200 or a.devices != os.cpu_count() or a.no_scaling \
        or a.no_memory or a.problems != ["passive-1", "psmc-4", "psmc-16"] or a.repeats != 4
    a.kind = "quick" if a.quick else ("custom" if custom else "default")
    q = a.quick
    a.duration = a.duration if a.duration is not None else (2.0 if q else 10.0)
    a.warmup = a.warmup if a.warmup is not None else (0.5 if q else 2.0)
    a.batch = a.batch or (64 if q else 256)
    a.precisions = a.precisions or (["float64"] if q else ["float64", "float32"])
    a.scaling_batch = a.scaling_batch or (16 if q else 64)
    a.memory_batch = a.memory_batch or (256 if q else 1024)
    a.nockpt_batches = a.nockpt_batches or ([16] if q else [32, 64])
    return a


# ---------------------------------------------------------------------------------------------
# children (jax imported here only)
# ---------------------------------------------------------------------------------------------
def _status(*keys):
    out = {}
    try:
        for line in open("/proc/self/status"):
            k, _, v = line.partition(":")
            if k in keys:
                out[k] = int(v.split()[0]) * 1024          # bytes
    except OSError:
        pass
    return out


def _malloc_trim():
    """glibc ``malloc_trim(0)``: return freed heap pages to the OS; False where unavailable."""
    try:
        import ctypes
        return bool(ctypes.CDLL("libc.so.6").malloc_trim(0))
    except (OSError, AttributeError):
        return False


def _reset_peak():
    """Reset VmHWM to the current RSS (Linux >= 4.0); False where not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


class Child:
    def __init__(self, args, precision):
        import jax
        if precision == "float64":
            jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp
        from jaxsusp import _compile, tune
        self.jax, self.jnp, self.tune, self.args, self.jit = jax, jnp, tune, args, _compile.jit
        self.precision = precision

    def problem(self, label, batch, checkpoint_every="default"):
        family, names = PROBLEMS[label]
        a, tune = self.args, self.tune
        p = tune.make_problem(family, names, batch=batch, n_val=a.n_val, duration=a.duration, dt=a.dt,
                              warmup=a.warmup, checkpoint_every=a.checkpoint_every or None)
        if checkpoint_every != "default":
            p = dataclasses.replace(p, checkpoint_every=checkpoint_every)
        raw = tune.initial_raw(p)
        size = sum(int(self.jnp.size(v)) for v in raw.values())
        stream, scale = tune.draw_roads(p, tune.training_key(p, 0), batch)
        dtype = str(next(iter(raw.values())).dtype)
        assert dtype == self.precision, (dtype, self.precision)
        return p, raw, stream, scale, size

    def fn(self, p, mode):
        # the library's jit, as the Tuner compiles its steps (float64: XLA:CPU options of jaxsusp._compile)
        tune, jit = self.tune, self.jit
        if mode in ("value", "value-xla"):       # the library's default engine (native kernel) / XLA's
            engine = "xla" if mode == "value-xla" else "auto"
            return jit(lambda r, s, sc: tune.loss_and_metrics(p, r, s, sc, engine)[0])
        if mode == "reverse-xla":              # the XLA engine's reverse mode (the default engine's)
            return jit(lambda r, s, sc: tune.gradient(p, r, s, sc, "reverse", "xla"))
        return jit(lambda r, s, sc: tune.gradient(p, r, s, sc, mode))

    def compile(self, f, *xs):
        t0 = time.perf_counter()
        c = f.lower(*xs).compile()
        t = time.perf_counter() - t0
        try:
            ma = c.memory_analysis()
            temp = int(ma.temp_size_in_bytes) if ma is not None else None
        except Exception:                     # noqa: BLE001 -- not every backend reports it
            temp = None
        return c, t, temp

    def timed(self, compiled: dict, *xs):
        """Time every compiled program ``repeats`` times, *interleaved* (one call of each in turn),
        so that a drift of the machine's speed moves the forward pass and the gradients alike and
        leaves their ratio alone; a program whose call exceeds ``--long`` s is not called again."""
        jax = self.jax
        return harness.interleaved({k: (lambda c=c: jax.block_until_ready(c(*xs))) for k, c in compiled.items()},
                                   self.args.repeats, self.args.long)

    def measure(self, label, batch, log, extra=()):
        """Forward value and both gradient modes of one problem (and the ``extra`` modes): result rows."""
        import numpy as np
        p, raw, stream, scale, size = self.problem(label, batch)
        rows, grads = [], {}
        n_dev = len(self.jax.devices())
        modes = ("value", "value-xla") + MODES + tuple(extra)
        compiled = {mode: self.compile(self.fn(p, mode), raw, stream, scale) for mode in modes}
        times, outs = self.timed({m: compiled[m][0] for m in modes}, raw, stream, scale)
        for mode in modes:
            _, t_c, temp = compiled[mode]
            ts, out = times[mode], outs[mode]
            if not mode.startswith("value"):
                loss, g = out
                flat = np.concatenate([np.ravel(np.asarray(v, np.float64)) for v in g.values()])
                grads[mode] = flat
                finite = bool(np.all(np.isfinite(flat))) and bool(np.isfinite(float(loss)))
            else:
                loss, finite = out, bool(np.isfinite(float(out)))
            row = dict(problem=label, family=PROBLEMS[label][0], names=list(PROBLEMS[label][1]), n_params=size,
                       precision=self.precision, batch=batch, duration=self.args.duration, mode=mode,
                       compile_s=t_c, times=ts, steady=min(ts), temp_bytes=None if temp is None else temp * n_dev,
                       loss=float(loss), finite=finite)
            rows.append(row)
            log(f"  {self.precision} {label:9s} B={batch:<5d} {mode:8s} compile {t_c:6.1f} s  steady "
                f"{min(ts):7.3f} s  ({', '.join(f'{t:.3f}' for t in ts)})")
        if "reverse" in grads and "forward" in grads:
            f = grads["forward"]
            for row in rows:
                if row["mode"] in grads:          # each gradient against forward mode's
                    row["mode_agreement"] = float(np.max(np.abs(grads[row["mode"]] - f)) /
                                                  max(float(np.max(np.abs(f))), 1e-300))
        return rows


def child_timing(args):
    c = Child(args, args.precision)
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    out = dict(devices=len(c.jax.devices()), jax=c.jax.__version__, rows=[], load=[loadavg()])
    items = args.items.split(",")
    if "1" in items:
        for label in args.problems:
            out["rows"] += [dict(r, item=1) for r in c.measure(label, args.batch, log, extra=("reverse-xla",))]
            out["load"].append(loadavg())
    if "2" in items:
        for label in args.scaling_problems:
            out["rows"] += [dict(r, item=2) for r in c.measure(label, args.scaling_batch, log)]
            out["load"].append(loadavg())
    with open(args.json, "w") as fh:
        json.dump(out, fh)


def child_memory(args):
    base = _status("VmHWM", "VmRSS")
    c = Child(args, args.precision)
    ck = None if args.mem_ckpt == "none" else int(args.mem_ckpt)
    p, raw, stream, scale, size = c.problem(args.memory_problem, args.mem_batch, checkpoint_every=ck)
    c.jax.block_until_ready(stream)
    before = _status("VmHWM", "VmRSS")
    comp, t_c, temp = c.compile(c.fn(p, "value" if args.case == "fwd" else "reverse"), raw, stream, scale)
    trimmed = _malloc_trim()      # give the compiler's freed heap back, so RSS counts live memory
    compiled = _status("VmHWM", "VmRSS")
    reset = _reset_peak()
    t0 = time.perf_counter()
    out = c.jax.block_until_ready(comp(raw, stream, scale))
    t_run = time.perf_counter() - t0
    end = _status("VmHWM", "VmRSS")
    with open(args.json, "w") as fh:
        json.dump(dict(import_=base, before=before, compiled=compiled, end=end, reset=reset, trimmed=trimmed,
                       compile_s=t_c,
                       run_s=t_run, temp_bytes=None if temp is None else temp * len(c.jax.devices()),
                       n_params=size, finite=bool(c.jnp.all(c.jnp.isfinite(c.jnp.asarray(
                           out if args.case == "fwd" else out[0]))))), fh)


# ---------------------------------------------------------------------------------------------
# parent
# ---------------------------------------------------------------------------------------------
def run_child(argv, log, timeout=1800):
    """Run this script as a child; returns (json result, ru_maxrss bytes, wall s)."""
    fd, path = tempfile.mkstemp(suffix=".json", prefix="bench_gradient_")
    os.close(fd)
    cmd = harness.child_command("gradient", argv + ["--json", path])
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=None, stderr=None, env=harness.child_env())
    try:
        deadline = time.monotonic() + timeout
        while True:
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() > deadline:
                proc.kill()
                pid, status, ru = os.wait4(proc.pid, 0)
                raise RuntimeError(f"child timed out: {' '.join(cmd)}")
            time.sleep(0.05)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"child failed (rc {proc.returncode}): {shlex.join(cmd)}")
        with open(path) as fh:
            res = json.load(fh)
        return res, ru.ru_maxrss * 1024, wall
    finally:
        os.unlink(path)


def common_argv(args):
    return ["--duration", repr(args.duration), "--dt", repr(args.dt), "--warmup", repr(args.warmup),
            "--checkpoint-every", str(args.checkpoint_every), "--batch", str(args.batch),
            "--scaling-batch", str(args.scaling_batch), "--repeats", str(args.repeats), "--long", repr(args.long),
            "--n-val", str(args.n_val), "--devices", str(args.devices), "--memory-problem", args.memory_problem,
            "--problems", *args.problems, "--scaling-problems", *args.scaling_problems]


def gb(x):
    return "" if x is None else f"{x / 1e9:.2f}"


def f3(x):
    return "" if x is None else (f"{x:.3f}" if x < 100 else f"{x:.1f}")


def report(args, timing, memory, meta):
    rows = [r for res in timing.values() for r in res["rows"]]
    fwd = {(r["item"], r["precision"], r["problem"]): r["steady"] for r in rows if r["mode"] == "value"}
    fwd_xla = {(r["item"], r["precision"], r["problem"]): r["steady"] for r in rows if r["mode"] == "value-xla"}
    L = []
    L.append(f"## Gradient cost ({args.kind} run, {meta['date']})")
    L.append("")
    L.append(f"Tuning loss of `jaxsusp.tune` (`make_problem(family, names, ...)`), ISO 8608 class C roads at 20 m/s "
             f"generated in the rollout, RK4 at dt = {args.dt * 1e3:g} ms, {args.duration:g} s per road "
             f"(warm-up {args.warmup:g} s), batch sharded over {args.devices} host devices. *forward* = `jit` of the "
             f"loss value alone (`loss_and_metrics(...)[0]`, on the library's default engine: the native kernel for "
             f"every family here; *forward (XLA)* the same on `engine='xla'`); *reverse* = `jit(tune.gradient(..., 'reverse'))` "
             f"(`value_and_grad` on the default engine: the native kernel's adjoint, `jaxsusp/_native/adjoint.h`, checkpoints every "
             f"`native.ADJOINT_CHECKPOINT` samples, segments replayed); *reverse, XLA engine* = the same with "
             f"`engine='xla'` (through the XLA scan checkpointed every {args.checkpoint_every} steps, each control "
             f"period rematerialised: the gradient before the adjoint); *forward mode* = `jit(tune.gradient(..., 'forward'))` (`vmap` of `jvp` over the basis tangents, the XLA engine's JVP, one primal pass). steady = min of "
             f"{args.repeats} calls of the AOT-compiled program (one call where it exceeds {args.long:g} s), the programs of a problem called in turn; compile = "
             f"`lower().compile()`. Ratio = gradient steady / forward steady (the default engine's), same process, same "
             f"roads; *x forward (XLA)* against the XLA engine's forward.")
    L.append("")
    # ---- item 1
    verdicts = []
    if any(r["item"] == 1 for r in rows):
        L.append(f"### 1. Gradient step vs forward rollout ({args.batch} roads x {args.duration:g} s)")
        L.append("")
        t = []
        best = {}
        for r in rows:
            if r["item"] != 1:
                continue
            key = (1, r["precision"], r["problem"])
            base, base_xla = fwd[key], fwd_xla.get(key, float("nan"))
            ratio = r["steady"] / base
            ratio_xla = r["steady"] / base_xla
            if r["mode"] in MODES:
                key = (r["precision"], r["problem"])
                if key not in best or ratio < best[key][1]:
                    best[key] = (r["mode"], ratio, r["n_params"], ratio_xla)
            t.append([r["problem"], r["n_params"], r["precision"],
                      {"value": "forward (loss only)", "value-xla": "forward (XLA)", "reverse": "reverse",
                       "forward": "forward mode", "reverse-xla": "reverse, XLA engine"}[r["mode"]],
                      f"{r['compile_s']:.1f}", f3(r["steady"]), f"{ratio:.2f}", f"{ratio_xla:.2f}",
                      gb(r["temp_bytes"]),
                      "" if r["mode"].startswith("value") else f"{r.get('mode_agreement', float('nan')):.1e}",
                      "yes" if r["finite"] else "**no**"])
        L.append(md_table(["problem", "scalars", "precision", "what", "compile s", "steady s", "x forward",
                           "x forward (XLA)", "XLA temp GB", "rev vs fwd-mode grad (max rel)", "finite"], t))
        L.append("")
        L.append("Best mode per problem (target: gradient step <= "
                 f"{TARGET_RATIO:g}x the forward rollout for up to 16 parameters):")
        L.append("")
        bt = []
        for (prec, prob), (mode, ratio, n, ratio_xla) in best.items():
            ok = ratio <= TARGET_RATIO
            verdicts.append(ok if n <= 16 else None)
            bt.append([prob, n, prec, mode, f"{ratio:.2f}", f"{ratio_xla:.2f}", "met" if ok else "**missed**"])
        L.append(md_table(["problem", "scalars", "precision", "best mode", "x forward", "x forward (XLA)",
                           f"<= {TARGET_RATIO:g}x"], bt))
        L.append("")
        allok = all(v for v in verdicts if v is not None)
        L.append(f"**Target 1 (gradient <= {TARGET_RATIO:g}x forward, <= 16 parameters): "
                 f"{'met' if allok else 'missed'}**" + ("" if allok else " for: " + ", ".join(
                     f"{prob} {prec} ({ratio:.1f}x, {mode})" for (prec, prob), (mode, ratio, n, _) in best.items()
                     if n <= 16 and ratio > TARGET_RATIO)) + ".")
        L.append("")
    # ---- item 2
    if any(r["item"] == 2 for r in rows):
        L.append(f"### 2. Forward vs reverse mode against the number of parameters ({args.scaling_batch} roads x "
                 f"{args.duration:g} s, float64)")
        L.append("")
        t = []
        by = {}
        for r in rows:
            if r["item"] == 2 and not r["mode"].startswith("value"):
                by.setdefault((r["precision"], r["problem"]), {})[r["mode"]] = r
        for (prec, prob), d in by.items():
            base = fwd[(2, prec, prob)]
            rv, fm = d.get("reverse"), d.get("forward")
            n = (rv or fm)["n_params"]
            t.append([prob, n, prec, f3(base), f3(rv["steady"]), f"{rv['steady'] / base:.2f}",
                      f3(fm["steady"]), f"{fm['steady'] / base:.2f}",
                      f"{(fm['steady'] / base - 1) / n:.2f}",
                      "reverse" if rv["steady"] < fm["steady"] else "forward",
                      f"{rv['compile_s']:.0f} / {fm['compile_s']:.0f}"])
        L.append(md_table(["problem", "scalars", "precision", "forward s", "reverse s", "reverse x fwd",
                           "forward-mode s", "fwd-mode x fwd", "fwd-mode extra x fwd per scalar", "faster",
                           "compile s rev / fwd-mode"], t))
        L.append("")
    # ---- item 3
    if memory:
        mp = PROBLEMS[args.memory_problem]
        L.append(f"### 3. Peak memory of the reverse-mode gradient ({args.memory_problem}: {', '.join(mp[1])}, "
                 f"float64, {args.duration:g} s roads)")
        L.append("")
        L.append("Each line is a fresh subprocess: import, `make_problem`, roads, `lower().compile()`, one call. "
                 "*peak RSS* = the child's whole-life peak (`ru_maxrss` from `os.wait4`; `VmHWM` agrees); "
                 "*run peak* = `VmHWM` during the call alone (reset through `/proc/self/clear_refs` after "
                 "compiling and `malloc_trim(0)`); *call adds* = run peak - RSS just before the call (what the "
                 "call itself allocates: residuals, buffers); extra = gradient child - forward-only child of the "
                 "same batch.")
        L.append("")
        t = []
        extra = {}
        for (ck, B), d in memory.items():
            g, f = d["grad"], d["fwd"]
            ex = g["maxrss"] - f["maxrss"]
            ex_run = g["res"]["end"].get("VmHWM", 0) - f["res"]["end"].get("VmHWM", 0)
            adds = {k: v["res"]["end"].get("VmHWM", 0) - v["res"]["compiled"].get("VmRSS", 0) for k, v in d.items()}
            ex_call = adds["grad"] - adds["fwd"]
            extra[(ck, B)] = (ex, ex_run, g["res"]["temp_bytes"], ex_call)
            t.append([ck, B, gb(f["maxrss"]), gb(g["maxrss"]), f"**{gb(ex)}**", gb(f["res"]["end"].get("VmHWM")),
                      gb(g["res"]["end"].get("VmHWM")), gb(ex_run), gb(adds["fwd"]), gb(adds["grad"]),
                      f"**{gb(ex_call)}**", gb(g["res"]["temp_bytes"]),
                      f"{f['res']['run_s']:.1f} / {g['res']['run_s']:.1f}"])
        L.append(md_table(["checkpoint_every", "roads", "forward peak RSS GB", "gradient peak RSS GB",
                           "extra GB", "forward run peak GB", "gradient run peak GB", "extra (run) GB",
                           "forward call adds GB", "gradient call adds GB", "extra (call) GB",
                           "gradient XLA temp GB", "call s fwd / grad"], t))
        L.append("")
        ck_rows = [(B, v) for (ck, B), v in extra.items() if ck != "none"]
        nk_rows = sorted((B, v) for (ck, B), v in extra.items() if ck == "none")
        target_B = 1024
        if ck_rows:
            B, (ex, ex_run, temp, ex_call) = max(ck_rows)
            f_ = target_B / B
            for what, v in (("whole-process peak RSS", ex), ("memory the call allocates", ex_call)):
                ok = v * f_ < TARGET_EXTRA_GB * 1e9
                L.append(f"**Target 3 (< {TARGET_EXTRA_GB:g} GB extra for {target_B} roads x 10 s), by {what}: "
                         f"{'met' if ok else 'missed'}** with `checkpoint_every = {args.checkpoint_every}`: "
                         f"{gb(v)} GB extra at {B} roads x {args.duration:g} s"
                         + (f" (scaled to {target_B} roads: {gb(v * f_)} GB)" if B != target_B else "")
                         + (" -- a quick run, not 10 s roads" if args.duration != 10.0 else "") + ".")
                L.append("")
        if nk_rows:
            per_road = [v[0] / B for B, v in nk_rows]
            slope = None
            if len(nk_rows) >= 2:
                (b0, v0), (b1, v1) = nk_rows[0], nk_rows[-1]
                slope = (v1[0] - v0[0]) / (b1 - b0)
            est = (slope or per_road[-1]) * target_B
            L.append(f"With `checkpoint_every = None` (it bounds the XLA engine's reverse mode only; the native kernel's "
                     f"adjoint, the default here, checkpoints every `native.ADJOINT_CHECKPOINT` samples whatever it is): "
                     f"{', '.join(f'{gb(v[0])} GB at {B} roads' for B, v in nk_rows)} "
                     f"({', '.join(f'{p / 1e6:.0f}' for p in per_road)} MB per road"
                     + (f"; slope {slope / 1e6:.0f} MB per road" if slope else "")
                     + f"), i.e. about **{est / 1e9:.0f} GB for {target_B} roads** (linear extrapolation, "
                       f"not run).")
        L.append("")
    L.append(f"Command `{meta['command']}` (children: the same subcommand with --child timing|memory); wall "
             f"{meta['total']:.0f} s; machine, versions and commit in the JSON result.")
    if meta["others"] > 0.15:
        L.append("")
        L.append(f"**Noisy machine:** other processes used {meta['others']:.2f} of the {os.cpu_count()} CPUs on "
                 "average during this run; the ratios (gradient and forward timed minutes apart in one process) "
                 "are more reliable than the absolute times.")
    return "\n".join(L) + "\n"


def main(argv=None):
    args = parse_args(argv)
    if args.child:
        set_device_count(args.devices)
        return child_timing(args) if args.child == "timing" else child_memory(args)
    run = harness.Run("gradient", argv, args.kind, {
        k: getattr(args, k) for k in ("duration", "dt", "warmup", "checkpoint_every", "batch", "problems", "precisions",
                                      "scaling_batch", "scaling_problems", "no_scaling", "memory_problem",
                                      "memory_batch", "nockpt_batches", "no_memory", "repeats", "long", "devices")})
    log = lambda s: print(s, flush=True)  # noqa: E731
    log(f"gradient ({args.kind}): load {run.load0}")
    base = common_argv(args)
    timing = {}
    for prec in args.precisions:
        items = "1,2" if (prec == "float64" and not args.no_scaling) else "1"
        log(f"[timing] {prec}, items {items}")
        timing[prec], _, wall = run_child(["--child", "timing", "--precision", prec, "--items", items] + base, log)
        log(f"  ({wall:.0f} s)")
    if args.no_scaling is False and "float64" not in args.precisions:
        log("[timing] float64, item 2")
        timing["float64"], _, _ = run_child(["--child", "timing", "--precision", "float64", "--items", "2"] + base, log)
    memory = {}
    if not args.no_memory:
        cases = [(str(args.checkpoint_every), args.memory_batch)] + [("none", B) for B in args.nockpt_batches]
        for ck, B in cases:
            d = {}
            for case in ("fwd", "grad"):
                res, maxrss, wall = run_child(["--child", "memory", "--case", case, "--mem-batch", str(B),
                                               "--mem-ckpt", ck, "--precision", "float64"] + base, log)
                d[case] = dict(res=res, maxrss=maxrss, wall=wall)
                log(f"[memory] checkpoint_every={ck:4s} B={B:<5d} {case:4s} peak RSS {maxrss / 1e9:.2f} GB "
                    f"(VmHWM {res['end'].get('VmHWM', 0) / 1e9:.2f} GB during the call, compile {res['compile_s']:.1f} s, "
                    f"call {res['run_s']:.1f} s, XLA temp {gb(res['temp_bytes'])} GB; {wall:.0f} s)")
            memory[(ck, B)] = d
    meta = run.result()
    meta.update(total=meta["wall_s"], others=meta["load"]["other_cpus"] or 0.0)
    text = report(args, timing, memory, meta)
    print()
    print(text)
    record(run, args, timing, memory)
    return run.finish(args.results_dir)


MODE_NAMES = {"value": "forward", "value-xla": "forward (XLA engine)", "reverse": "reverse-mode gradient",
              "forward": "forward-mode gradient", "reverse-xla": "reverse-mode gradient (XLA engine)"}


def record(run, args, timing, memory):
    """Each gradient's steady time against the forward rollout of the same problem and batch (same process),
    each memory figure against the forward-only child of the same batch."""
    rows = [r for res in timing.values() for r in res["rows"]]
    fwd = {(r["item"], r["precision"], r["problem"]): r for r in rows if r["mode"] == "value"}
    for r in rows:
        base = fwd.get((r["item"], r["precision"], r["problem"]))
        if r["mode"] == "value" or base is None:
            continue
        B = args.batch if r["item"] == 1 else args.scaling_batch
        run.figure(f"{r['problem']} {r['precision']} B={B}: {MODE_NAMES[r['mode']]}", r["steady"], "s",
                   f"forward {r['problem']} {r['precision']} B={B}", base["steady"],
                   summary=r["item"] == 1 and r["mode"] in ("reverse", "reverse-xla")
                   and r["problem"] != "psmc-64", problem=r["problem"], precision=r["precision"], mode=r["mode"],
                   n_params=r["n_params"], batch=B, compile_s=r["compile_s"], item=r["item"])
        if r.get("mode_agreement") is not None:
            run.check(f"{r['problem']} {r['precision']} {r['mode']} vs forward-mode gradient (max rel)",
                      r["mode_agreement"])
        run.check(f"{r['problem']} {r['precision']} {r['mode']}: finite", 0.0 if r["finite"] else 1.0, 0.0)
    for (ck, B), d in memory.items():
        run.figure(f"peak RSS, reverse-mode gradient {args.memory_problem} B={B}, checkpoint_every={ck}",
                   d["grad"]["maxrss"] / 1e9, "GB", f"forward only, B={B}", d["fwd"]["maxrss"] / 1e9,
                   summary=ck != "none", batch=B, checkpoint_every=ck)
