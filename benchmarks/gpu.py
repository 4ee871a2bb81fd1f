"""The XLA engine's throughput on an accelerator: ``simulate_metrics`` for 1e4 to 1e6 cars, passive and PSMC.

What one call runs is what a ``jaxsusp sweep`` chunk runs (``jaxsusp.sweep._run_chunk``): one key per car
(``fold_in`` of the seed with the realisation), the ISO 8608 road (class C, 20 m/s) generated inside the
rollout by :func:`jaxsusp.road.iso8608_stream`, RK4 at ``--dt``, the default streaming metrics, the batch
sharded over the local devices; here always on ``engine="xla"`` (the native kernel is a CPU kernel), float32
by default. For each batch, passive and PSMC are timed in turn: compile = first call - steady, steady = min
of ``--repeats`` calls. Figures: PSMC against passive of the same batch, passive against passive of the
smallest batch (what the batch buys). A configuration that the time left in ``--budget`` cannot hold (its
time estimated from the previous batch) is skipped and named in the result; the JSON result is rewritten
after every configuration, so a run stopped from outside keeps what it measured.

Usage (``benchmarks/gpu.sh`` wraps it with a hard time limit)::

    python3 -m benchmarks gpu                      # 1e4, 1e5, 1e6 cars x 2 s, float32 (on an accelerator)
    python3 -m benchmarks gpu --quick              # 64 and 256 cars x 0.2 s: runs anywhere, seconds
"""
from __future__ import annotations

import argparse
import os
import sys
import time

from . import harness
from .harness import md_table

ROAD_CLASS, SPEED, SEED = "C", 20.0, 0
DEFAULT = dict(batches=[10_000, 100_000, 1_000_000], duration=2.0, repeats=2)
QUICK = dict(batches=[64, 256], duration=0.2, repeats=2)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python3 -m benchmarks gpu", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=None, help="cars per call (default 1e4 1e5 1e6)")
    ap.add_argument("--duration", type=float, default=None, help="simulated seconds per car (default 2)")
    ap.add_argument("--dt", type=float, default=1e-3, help="RK4 step [s] (default 1e-3)")
    ap.add_argument("--warmup", type=float, default=0.5,
                    help="metric warm-up [s] (default 0.5; half the duration where that is shorter)")
    ap.add_argument("--precision", choices=["float32", "float64"], default="float32")
    ap.add_argument("--controllers", nargs="+", choices=["passive", "psmc"], default=["passive", "psmc"])
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per figure, min reported (default 2)")
    ap.add_argument("--chunk-elements", type=float, default=2.5e8,
                    help="road samples x cars x 4 generated per chunk, at most (default 2.5e8: 1 GB in float32); "
                         "chunk_steps: the largest of 1000, 500, 250, 200, 100, 50, 20, 10 under this / (4 x batch)")
    ap.add_argument("--budget", type=float, default=240.0,
                    help="seconds for the measurements; a configuration that would run past them is skipped "
                         "(default 240)")
    ap.add_argument("--allow-cpu", action="store_true", help="run the full sizes even without an accelerator")
    harness.add_common(ap, "64 and 256 cars x 0.2 s (a check that the script runs, on any machine)")
    a = ap.parse_args(argv)
    harness.fill_defaults(a, DEFAULT, QUICK, extra_custom=a.dt != 1e-3 or a.precision != "float32"
                          or a.controllers != ["passive", "psmc"])
    return a


def chunk_steps(B: int, n_steps: int, chunk_elements: float) -> int:
    """Road samples per chunk: the largest of 1000, 500, ... 10 (whole control periods) under the memory bound."""
    limit = chunk_elements // (4 * B)
    c = next((c for c in (1000, 500, 250, 200, 100, 50, 20, 10) if c <= limit), 10)
    return int(min(c, n_steps))


def main(argv=None) -> int:
    a = parse_args(argv)
    if a.precision == "float64":
        os.environ.setdefault("JAX_ENABLE_X64", "1")
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxsusp as js

    backend = jax.default_backend()
    devices = jax.devices()
    print(f"gpu benchmark: backend {backend}, {len(devices)} device(s): "
          f"{', '.join(sorted({getattr(d, 'device_kind', d.platform) for d in devices}))}", flush=True)
    if backend == "cpu" and not (a.quick or a.allow_cpu):
        print("no accelerator: jax runs on the CPU (install jax with CUDA there, or pass --quick / --allow-cpu)",
              file=sys.stderr)
        return 2
    dtype = jnp.float32 if a.precision == "float32" else jnp.float64
    n_steps = int(round(a.duration / a.dt))
    warmup = a.warmup if a.duration > 2 * a.warmup else a.duration / 2
    run = harness.Run("gpu", argv, a.kind, dict(batches=a.batches, duration=a.duration, dt=a.dt, warmup=warmup,
                                                 precision=a.precision, controllers=a.controllers,
                                                 repeats=a.repeats, engine="xla", backend=backend,
                                                 devices=len(devices), road=f"ISO 8608 class {ROAD_CLASS}, "
                                                 f"{SPEED:g} m/s, iso8608_stream", budget_s=a.budget))
    car = js.VehicleParams.paper(dtype=dtype)
    ctrls = {"passive": js.controllers.passive(), "psmc": js.controllers.psmc(js.VehicleParams.paper())}
    base = jax.random.PRNGKey(SEED)

    def call_for(c, B):
        chunk = chunk_steps(B, n_steps, a.chunk_elements)

        def call():
            keys = jax.vmap(lambda r: jax.random.fold_in(base, r))(jnp.arange(B))
            s = js.road.iso8608_stream(keys, ROAD_CLASS, SPEED, a.duration, a.dt)
            s = s.replace(gd=s.gd.astype(dtype), speed=s.speed.astype(dtype), wheelbase=s.wheelbase.astype(dtype))
            out = js.simulate_metrics(car, ctrls[c], s, a.dt, warmup=warmup, chunk_steps=chunk, engine="xla")
            return jax.block_until_ready(out)
        return call, chunk

    rows, res, skipped = [], {}, []
    t_start = time.perf_counter()
    for B in a.batches:
        for c in a.controllers:
            prev = [r for r in rows if r["controller"] == c]
            if prev:       # the time this configuration needs, from the previous batch of the same controller
                p = prev[-1]
                est = p["compile"] + (a.repeats + 1) * p["steady"] * B / p["batch"]
                left = a.budget - (time.perf_counter() - t_start)
                if est > left:
                    skipped.append(f"{c} B={B}: estimated {est:.0f} s, {left:.0f} s left")
                    print(f"  skipped {skipped[-1]}", flush=True)
                    continue
            call, chunk = call_for(c, B)
            m = harness.first_and_steady(call, a.repeats)
            out = m.pop("out")
            diverged = int(np.sum(np.asarray(out["diverged"])))
            heave = np.asarray(out["heave_acc_rms"], np.float64)
            del out
            vs = B * n_steps * a.dt / m["steady"]
            r = dict(controller=c, batch=B, chunk_steps=chunk, compile=m["compile"], steady=m["steady"],
                     median=m["median"], vs=vs, car_steps=B * n_steps / m["steady"], diverged=diverged,
                     heave_mean=float(np.mean(heave)))
            rows.append(r)
            res[(c, B)] = r
            print(f"  {c:8s} B={B:>8d} (chunk {chunk:4d}): compile {m['compile']:6.2f} s, steady {m['steady']:7.3f} s "
                  f"(median {m['median']:.3f}), {vs:12,.0f} vehicle-s/s, {r['car_steps']:.3e} car-steps/s, "
                  f"diverged {diverged}", flush=True)
            record(run, a, res, skipped)
            run.save(a.results_dir)                  # rewritten after every configuration
    print()
    print(md_table(["controller", "cars", "chunk steps", "compile s", "steady s", "vehicle-s/s", "car-steps/s",
                    "x passive (same cars)"],
                   [[r["controller"], f"{r['batch']:,}", r["chunk_steps"], f"{r['compile']:.2f}", f"{r['steady']:.3f}",
                     f"{r['vs']:,.0f}", f"{r['car_steps']:.3e}",
                     f"{r['vs'] / res[('passive', r['batch'])]['vs']:.3f}" if ("passive", r["batch"]) in res else ""]
                    for r in rows]))
    for s in skipped:
        print(f"skipped: {s}")
    record(run, a, res, skipped)
    return run.finish(a.results_dir)


def record(run, a, res, skipped):
    """(Re)build the run's figures from the configurations measured so far."""
    run.figures, run.checks = [], []
    b0 = min((B for c, B in res if c == "passive"), default=None)
    for (c, B), r in sorted(res.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        cfg = dict(controller=c, batch=B, precision=a.precision, duration=a.duration, chunk_steps=r["chunk_steps"],
                   compile_s=r["compile"], steady_s=r["steady"], median_s=r["median"], car_steps_per_s=r["car_steps"])
        if c == "psmc" and ("passive", B) in res:
            run.figure(f"psmc {a.precision} B={B:,}", r["vs"], "vehicle-s/s", f"passive {a.precision} B={B:,}",
                       res[("passive", B)]["vs"], summary=True, **cfg)
        elif c == "passive" and b0 is not None and B != b0:
            run.figure(f"passive {a.precision} B={B:,}", r["vs"], "vehicle-s/s", f"passive {a.precision} B={b0:,}",
                       res[("passive", b0)]["vs"], summary=True, **cfg)
        else:              # the peer of the others
            run.figure(f"{c} {a.precision} B={B:,}", r["vs"], "vehicle-s/s", **cfg)
        run.check(f"diverged cars, {c} B={B} (must be 0)", r["diverged"], 0)
    run.extra["skipped"] = list(skipped)
