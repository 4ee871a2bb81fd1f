"""The learned policy's gradient step against its forward pass (the issue's target: at most 5x, as for PSMC).

What is timed is what a ``jaxsusp tune tuning/policy.toml`` step compiles and runs: the library's ``jit``
(:mod:`jaxsusp._compile`) of ``tune.gradient(problem, raw, stream, scale, "reverse")`` (value and
gradient of the tuning loss with respect to every weight of :func:`jaxsusp.controllers.policy`, a
16-32-32-4 network by default; roads generated inside the rollout, class C at 20 m/s, RK4 at dt = 1 ms,
the recipe's 5 s roads with 1 s of warm-up, ``checkpoint_every = 200``), against the ``jit`` of the loss
alone (``tune.loss_and_metrics(...)[0]``, the forward rollout of the same batch, same roads). The policy
runs on the XLA engine (the native kernel does not know it: a check records the engine ``"auto"`` picks),
so its reverse mode is the XLA engine's: the checkpointed scan, every control period rematerialised. For
scale, the passive damper's problem (``vehicle.c1``) on the same engine and roads: what the engine's
reverse mode costs without a network. *steady* = min of ``--repeats`` interleaved calls (the programs of
one problem called in turn), *compile* = the first call minus steady. float32 runs in a child process
with ``jax_enable_x64`` off.

Usage::

    python3 -m benchmarks policy            # batches 16 and 64, float64 and float32 (~4 min on 2 cores)
    python3 -m benchmarks policy --quick    # 0.5 s roads, a 16-8-4 network, batch 4 (seconds)
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

from . import harness
from .harness import md_table

TARGET_RATIO = 5.0
DEFAULT = dict(batches=[16, 64], duration=5.0, warmup=1.0, hidden=[32, 32], precisions=["float64", "float32"],
               repeats=3)
QUICK = dict(batches=[4], duration=0.5, warmup=0.1, hidden=[8], precisions=["float64"], repeats=2)
#: label -> (family, tuned names)
PROBLEMS = {"policy": ("policy", ("weights",)), "passive-1": ("passive", ("vehicle.c1",))}


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python3 -m benchmarks policy", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=None, help="roads per gradient (default 16 64)")
    ap.add_argument("--duration", type=float, default=None, help="seconds per road (default 5)")
    ap.add_argument("--warmup", type=float, default=None, help="dropped from the metrics [s] (default 1)")
    ap.add_argument("--hidden", type=int, nargs="+", default=None, help="hidden widths (default 32 32)")
    ap.add_argument("--precisions", nargs="+", choices=["float64", "float32"], default=None,
                    help="default float64 float32")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per figure, min reported (default 3)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--precision", default="float64", help=argparse.SUPPRESS)
    ap.add_argument("--json", default=None, help=argparse.SUPPRESS)
    harness.add_common(ap, "smoke run: 0.5 s roads, a 16-8-4 network, batch 4, float64")
    a = ap.parse_args(argv)
    harness.fill_defaults(a, DEFAULT, QUICK)
    return a


def child(a) -> None:
    """One precision: every (problem, batch) timed, the rows written to ``a.json``."""
    import jax
    if a.precision == "float64":
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import jaxsusp as js
    from jaxsusp import _compile, tune
    rows = []
    for B in a.batches:
        for label, (family, names) in PROBLEMS.items():
            ctrl = js.controllers.policy(hidden=tuple(a.hidden)) if family == "policy" else None
            p = tune.make_problem(family, names, controller=ctrl, duration=a.duration, warmup=a.warmup, batch=B,
                                  n_val=4, speeds=(20.0,), checkpoint_every=200)
            raw = tune.initial_raw(p)
            stream, scale = tune.draw_roads(p, tune.training_key(p, 0), B)
            engine = "auto" if family == "policy" else "xla"       # the policy's default engine is the XLA one
            picked = tune.evaluate(p, p.base_vehicle, p.base_controller, stream, engine)["engine"]
            calls = {"forward": _compile.jit(lambda r, s, sc, p=p, e=engine: tune.loss_and_metrics(p, r, s, sc, e)[0]),
                     "gradient": _compile.jit(lambda r, s, sc, p=p, e=engine: tune.gradient(p, r, s, sc, "reverse", e))}
            first = {}
            for k, f in calls.items():
                t = harness.timed(lambda f=f: jax.block_until_ready(f(raw, stream, scale)), 1)[0][0]
                first[k] = t
            ts, outs = harness.interleaved({k: (lambda f=f: jax.block_until_ready(f(raw, stream, scale)))
                                            for k, f in calls.items()}, a.repeats)
            grad = outs["gradient"][1]
            finite = bool(all(np.all(np.isfinite(np.asarray(v))) for v in grad.values()))
            n = sum(int(np.size(v)) for v in raw.values())
            steady = {k: min(v) for k, v in ts.items()}
            rows.append(dict(problem=label, n_params=n, batch=B, precision=a.precision, engine=picked,
                             forward=steady["forward"], gradient=steady["gradient"],
                             compile={k: max(first[k] - steady[k], 0.0) for k in first}, times=ts, finite=finite))
            print(f"  {a.precision} {label:9s} B={B:<4d} ({n} scalars, {picked}): forward {steady['forward']:.3f} s, "
                  f"gradient {steady['gradient']:.3f} s = {steady['gradient'] / steady['forward']:.2f}x", flush=True)
    with open(a.json, "w") as fh:
        json.dump(rows, fh)


def main(argv=None):
    a = parse_args(argv)
    if a.child:
        return child(a)
    run = harness.Run("policy", argv, a.kind, dict(batches=a.batches, duration=a.duration, warmup=a.warmup,
                                                   hidden=a.hidden, precisions=a.precisions, repeats=a.repeats,
                                                   dt=1e-3, checkpoint_every=200, road="ISO 8608 class C, 20 m/s"))
    rows = []
    for prec in a.precisions:
        fd, path = tempfile.mkstemp(suffix=".json", prefix="bench_policy_")
        os.close(fd)
        try:
            cmd = harness.child_command("policy", ["--child", "--precision", prec, "--json", path,
                                                   "--batches", *map(str, a.batches), "--duration", repr(a.duration),
                                                   "--warmup", repr(a.warmup), "--hidden", *map(str, a.hidden),
                                                   "--repeats", str(a.repeats)])
            subprocess.run(cmd, cwd=harness.ROOT, env=harness.child_env(), check=True)
            with open(path) as fh:
                rows += json.load(fh)
        finally:
            os.unlink(path)
    table = []
    for r in rows:
        ratio = r["gradient"] / r["forward"]
        name = f"{r['problem']} {r['precision']} B={r['batch']}"
        run.figure(f"{name}: reverse-mode gradient", r["gradient"], "s", f"forward {name}", r["forward"],
                   summary=True, problem=r["problem"], n_params=r["n_params"], batch=r["batch"],
                   precision=r["precision"], engine=r["engine"], compile_s=r["compile"])
        run.check(f"{name}: finite gradient", 0.0 if r["finite"] else 1.0, 0.0)
        if r["problem"] == "policy":
            run.check(f"{name}: the engine 'auto' picks is xla", 0.0 if r["engine"] == "xla" else 1.0, 0.0)
        table.append([r["problem"], r["n_params"], r["precision"], r["batch"], f"{r['forward']:.3f}",
                      f"{r['gradient']:.3f}", f"{ratio:.2f}", r["engine"],
                      "" if r["problem"] != "policy" else "met" if ratio <= TARGET_RATIO else "**missed**"])
    print()
    print(md_table(["problem", "scalars", "precision", "roads", "forward s", "gradient s", "x forward", "engine",
                    f"<= {TARGET_RATIO:g}x"], table))
    return run.finish(a.results_dir)


if __name__ == "__main__":
    sys.exit(main())
