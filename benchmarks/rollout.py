"""Throughput of the batched passive rollout: jaxsusp against the NumPy and numba RK4 peers.

Everything is measured in ONE process, on the SAME ISO 8608 roads (class C, 20 m/s, generated once
with :func:`jaxsusp.road.iso8608` vmapped over keys), so every JAX figure can be given as a ratio to
numba measured minutes apart on the same (shared, noisy) machine:

* JAX through :func:`jaxsusp.simulate_metrics` (the fast batched path, batch-last layout, the batch
  sharded over ``--devices`` host devices made with ``XLA_FLAGS=--xla_force_host_platform_device_count``),
  float32 and float64, two variants:

  - ``kernel``: ``weighted=False, bands=()``: running sums and peaks only (closest to the peers);
  - ``full``: the default metrics (ISO 2631 weighting filters and band filters in the scan);
  - ``kernel-xla``, ``full-xla``: the same with ``engine="xla"``: the XLA engine, where the default
    (``engine="auto"``) runs the passive car on the fused native kernel of :mod:`jaxsusp.native`.

  Compile time (first call minus steady state) is reported apart from the steady-state wall time
  (min of ``--repeats`` calls).
* numba: ``benchmarks/peers.py:rk4_rollout_numba`` (``prange`` over the batch, threads = cores,
  compile excluded), float64 and float32, timed before AND after the JAX block (min of both rounds,
  so a drift of the machine's speed during the run does not bias the ratios one way).
* NumPy: ``rk4_rollout_numpy`` (vectorised over the batch) on a prefix of the roads
  (``--numpy-batch`` x ``--numpy-duration``), with numba timed on the same prefix for its ratio.
* JAX on 1 device: the same script re-run in a subprocess with ``--devices 1`` (the device count is
  fixed when jax is imported), so the sharding speed-up is visible.
* Agreement: RMS heave acceleration per road, JAX (with the damper regulariser switched off, i.e.
  the peers' exact ``sqrt(|v|) sgn(v)``) against numba, float64 within 1e-6 relative; NumPy against
  numba; 1 device against N devices.
* Analysis: flops per step (``cost_analysis`` of one RK4 step + metric update), kernels per step in
  the compiled scan body, per-step time against the batch size, the bare RK4 (numba's work) written
  directly in jnp, and an elementwise mul+add peak and a per-iteration loop overhead measured with
  small jnp kernels.

Usage::

    python3 -m benchmarks rollout                 # the default run (~5 min on 2 cores)
    python3 -m benchmarks rollout --quick         # smoke run (~1 min)
    python3 -m benchmarks rollout --batch 1024 --duration 10 --devices 2

Prints the tables; every run writes its figures (each against numba of the same precision and batch,
same run) and checks to ``benchmarks/results/rollout-<stamp>.json`` (``--results-dir``); the run's kind
(default / quick / custom: any option not at its default) is recorded with it.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import re
import statistics
import subprocess
import tempfile
import time

from . import harness
from .harness import ROOT, fmt_s, md_table, rel_err, set_device_count, timed

DEFAULT_BATCH = [1024, 4096]
DEFAULT_DURATION = 10.0
DEFAULT_DT = 1e-3
DEFAULT_REPEATS = 3
DEFAULT_NUMPY_DURATION = 2.0
ROAD_CLASS, SPEED, SEED = "C", 20.0, 0
EXACT_EPS = 1e-30   # damper regulariser "off": v / sqrt(|v| + 1e-30) == sqrt(|v|) sgn(v) to rounding
CHECK_RTOL = 1e-6   # float64 agreement required between JAX and the peers


# ---------------------------------------------------------------------------------------------
# arguments and environment (before jax is imported)
# ---------------------------------------------------------------------------------------------
def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python3 -m benchmarks rollout", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=None,
                    help=f"batch sizes (roads per rollout), default {DEFAULT_BATCH}")
    ap.add_argument("--duration", type=float, default=None, help=f"simulated seconds per road (default {DEFAULT_DURATION:g})")
    ap.add_argument("--dt", type=float, default=DEFAULT_DT, help="RK4 step [s] (default 1e-3)")
    ap.add_argument("--repeats", type=int, default=None,
                    help=f"timed repeats per figure (default {DEFAULT_REPEATS}), min is reported")
    ap.add_argument("--devices", type=int, default=os.cpu_count(),
                    help="host devices for the JAX batch sharding (default: os.cpu_count())")
    harness.add_common(ap, "smoke run: batch 256, 2 s, 2 repeats, small analysis")
    ap.add_argument("--numpy-batch", type=int, default=None, help="NumPy peer batch (default: the first --batch)")
    ap.add_argument("--numpy-duration", type=float, default=None,
                    help=f"NumPy peer duration [s] (default {DEFAULT_NUMPY_DURATION:g}; quick 1)")
    ap.add_argument("--no-single-device", action="store_true", help="skip the 1-device JAX subprocess")
    ap.add_argument("--single-device-variants", nargs="+", default=["kernel"], choices=["kernel", "full", "kernel-xla", "full-xla"],
                    help="variants timed on 1 device (default: kernel; add full for both, ~+1 min)")
    ap.add_argument("--no-analysis", action="store_true", help="skip the cost / scaling analysis")
    ap.add_argument("--jax-only-json", default=None, help=argparse.SUPPRESS)  # internal: child mode
    a = ap.parse_args(argv)
    a.kind = "quick" if a.quick else ("custom" if _custom(a) else "default")
    if a.batch is None:
        a.batch = [256] if a.quick else list(DEFAULT_BATCH)
    if a.duration is None:
        a.duration = 2.0 if a.quick else DEFAULT_DURATION
    if a.repeats is None:
        a.repeats = 2 if a.quick else DEFAULT_REPEATS
    a.numpy_batch = min(a.numpy_batch or a.batch[0], max(a.batch))
    a.numpy_duration = min(a.numpy_duration or (1.0 if a.quick else DEFAULT_NUMPY_DURATION), a.duration)
    return a


def _custom(a) -> bool:
    """Whether any option (as parsed, before the defaults are filled in) differs from the default run."""
    return (a.batch not in (None, DEFAULT_BATCH) or a.duration not in (None, DEFAULT_DURATION)
            or a.dt != DEFAULT_DT or a.devices != os.cpu_count() or a.repeats not in (None, DEFAULT_REPEATS)
            or a.numpy_batch not in (None, DEFAULT_BATCH[0])
            or a.numpy_duration not in (None, DEFAULT_NUMPY_DURATION)
            or a.no_single_device or a.single_device_variants != ["kernel"] or a.no_analysis)


# ---------------------------------------------------------------------------------------------
# the measurements
# ---------------------------------------------------------------------------------------------
class Bench:
    def __init__(self, args):
        import jax
        jax.config.update("jax_enable_x64", True)   # float64 runs; float32 runs pass float32 arrays
        import jax.numpy as jnp
        import numpy as np
        import jaxsusp as js
        self.jax, self.jnp, self.np, self.js = jax, jnp, np, js
        self.S = importlib.import_module("jaxsusp.simulate")   # the module (jaxsusp.simulate is the function)
        self.jit = importlib.import_module("jaxsusp._compile").jit   # the library's jit (float64: its XLA:CPU options)
        self.args = args
        self.dt = args.dt
        self.T = int(round(args.duration / args.dt)) + 1
        self.n_dev = len(jax.devices())
        self.ctrl = js.controllers.passive()
        # the default engine runs the passive car on the native kernel (jaxsusp.native); the -xla
        # variants time the XLA engine on the same problem
        self.variants = {"kernel": dict(weighted=False, bands=()), "full": {},
                         "kernel-xla": dict(weighted=False, bands=(), engine="xla"), "full-xla": dict(engine="xla")}
        self.dtypes = {"float64": jnp.float64, "float32": jnp.float32}

    # -- roads ---------------------------------------------------------------------------------
    def roads(self):
        """(B_max, T, 4) float64 numpy roads, ISO 8608 class C at 20 m/s, one key per road."""
        jax, jnp, js, np = self.jax, self.jnp, self.js, self.np
        B = max(self.args.batch)
        keys = jax.random.split(jax.random.key(SEED), B)
        gen = jax.vmap(lambda k: js.road.iso8608(k, ROAD_CLASS, SPEED, self.args.duration, self.dt,
                                                 dtype=jnp.float64))
        t0 = time.perf_counter()
        q = np.asarray(jax.block_until_ready(gen(keys)))
        self.road_time = time.perf_counter() - t0
        self.q64 = q
        self.q32 = q.astype(np.float32)
        return q

    def q_np(self, prec, B, T=None):
        q = self.q64 if prec == "float64" else self.q32
        return q[:B] if T is None else q[:B, :T]

    # -- JAX -----------------------------------------------------------------------------------
    def jax_one(self, prec, variant, B):
        jax, jnp, js = self.jax, self.jnp, self.js
        car = js.VehicleParams.paper(dtype=self.dtypes[prec])
        q = jnp.asarray(self.q_np(prec, B))
        kw = self.variants[variant]

        def call():
            return jax.block_until_ready(js.simulate_metrics(car, self.ctrl, q, self.dt, **kw))

        m = harness.first_and_steady(call, self.args.repeats)
        out = m.pop("out")
        res = dict(impl="jax", prec=prec, variant=variant, B=B, devices=self.n_dev, T=self.T, **m,
                   vs=B * (self.T - 1) * self.dt / m["steady"],
                   dtype_out=str(out["heave_acc_rms"].dtype),
                   diverged=int(self.np.sum(self.np.asarray(out["diverged"]))))
        heave = self.np.asarray(out["heave_acc_rms"])
        del out
        return res, heave

    def jax_all(self, log, variants=None):
        results, heave = [], {}
        variants = list(self.variants) if variants is None else variants
        for B in self.args.batch:
            for prec in ("float64", "float32"):
                for variant in variants:
                    r, h = self.jax_one(prec, variant, B)
                    results.append(r)
                    heave[f"{prec}/{variant}/{B}"] = h
                    log(f"  jax   {prec} {variant:10s} B={B:5d} dev={self.n_dev}: compile {r['compile']:6.2f} s, "
                        f"steady {r['steady']:7.3f} s (median {r['median']:.3f}), {r['vs']:10.0f} vehicle-s/s")
        return results, heave

    def jax_exact(self, prec, B):
        """Heave RMS of the JAX rollout with the damper regulariser off (the peers' exact law).

        ``VehicleParams.validate`` rejects such a damper_eps (it makes the gradient of a rollout
        at rest RK4-unstable), so this goes through the same compiled function as
        ``simulate_metrics`` (``_metrics_batch_last``) without the validation; the forward values
        are those of the article's sqrt(|v|) sgn(v) damper to rounding.
        """
        jax, jnp, js, S = self.jax, self.jnp, self.js, self.S
        car = js.VehicleParams.paper(dtype=self.dtypes[prec]).replace(damper_eps=EXACT_EPS)
        q = jnp.asarray(self.q_np(prec, B))
        from jaxsusp.engine.batching import batch_setup
        from jaxsusp.engine.select import native_engine
        native = native_engine("auto", car, self.ctrl, q.dtype)     # the engine simulate_metrics runs
        _, p_bl, c_bl, q_bl, x0_bl = batch_setup(car, self.ctrl, q, None)
        out = S._metrics_batch_last(p_bl, c_bl, q_bl, x0_bl, dt=float(self.dt), n_sub=1,
                                    checkpoint_every=None, chunk_steps=None, warmup=0.0, weighted=False,
                                    bands=(), travel_limit=None, force_limit=None, truncate=False,
                                    use_native=native)
        return self.np.asarray(jax.block_until_ready(out["heave_acc_rms"]))

    # -- peers ---------------------------------------------------------------------------------
    def peers(self):
        import numba

        from . import peers
        numba.set_num_threads(os.cpu_count())
        self.peers_mod, self.numba = peers, numba
        self.p = peers.params_tuple(peers.PAPER)
        for prec in ("float64", "float32"):   # compile both signatures (excluded from the timings)
            peers.rk4_rollout_numba(self.p, self.q_np(prec, 2, 5), self.dt)

    def numba_round(self, store, log, tag):
        for B in self.args.batch:
            for prec in ("float64", "float32"):
                q = self.q_np(prec, B)
                ts, (sumsq, _) = timed(lambda: self.peers_mod.rk4_rollout_numba(self.p, q, self.dt),
                                       self.args.repeats)
                key = (prec, B)
                store.setdefault(key, dict(impl="numba", prec=prec, variant="sum sq", B=B,
                                           devices=f"{self.numba.get_num_threads()} thr", T=self.T,
                                           times=[], compile=None))
                store[key]["times"] += ts
                store[key]["heave"] = self.np.sqrt(sumsq / self.T)
                log(f"  numba {prec} ({tag}) B={B:5d}: {min(ts):7.3f} s  {B * (self.T - 1) * self.dt / min(ts):10.0f} vehicle-s/s")

    def numpy_peer(self, log):
        B, T = self.args.numpy_batch, int(round(self.args.numpy_duration / self.dt)) + 1
        out = {}
        for prec in ("float64", "float32"):
            q = self.q_np(prec, B, T)
            q = self.np.ascontiguousarray(q)
            reps = max(1, min(2, self.args.repeats))
            ts, (acc, _) = timed(lambda: self.peers_mod.rk4_rollout_numpy(self.p, q, self.dt), reps)
            tn, (sumsq, _) = timed(lambda: self.peers_mod.rk4_rollout_numba(self.p, q, self.dt),
                                   self.args.repeats)
            vs = B * (T - 1) * self.dt / min(ts)
            vs_numba = B * (T - 1) * self.dt / min(tn)
            heave_np = self.np.sqrt(self.np.mean(acc[:, :, 0].astype(self.np.float64) ** 2, axis=1))
            heave_nb = self.np.sqrt(sumsq.astype(self.np.float64) / T)
            out[prec] = dict(impl="numpy", prec=prec, variant="accel hist", B=B, T=T, devices="1 thr",
                             times=ts, steady=min(ts), median=statistics.median(ts), compile=None, vs=vs,
                             numba_same=vs_numba, ratio=vs / vs_numba, err_vs_numba=rel_err(heave_np, heave_nb))
            log(f"  numpy {prec} B={B} x {self.args.numpy_duration:g} s: {min(ts):.3f} s, {vs:8.0f} vehicle-s/s "
                f"(numba same problem {vs_numba:.0f}); |numpy-numba| heave rms rel {out[prec]['err_vs_numba']:.1e}")
        return out

    # -- analysis ------------------------------------------------------------------------------
    def step_cost(self, prec, variant, B_dev):
        """cost_analysis flops of ONE integration step (RK4 + metric update) per car, and the
        kernels (fusions, copies, ...) in the compiled while body of the whole rollout."""
        jax, jnp, js = self.jax, self.jnp, self.js
        from jaxsusp.integrate import rk4_step
        from jaxsusp.model import CarState, car_matrices, state_derivative
        from jaxsusp.streaming import streaming_summary
        from jaxsusp._tree import to_batch_last, event_ndims
        dtype = self.dtypes[prec]
        car = js.VehicleParams.paper(dtype=dtype)
        p_bl = to_batch_last(car, event_ndims(car), (B_dev,))
        kw = dict(weighted=False, bands=()) if variant == "kernel" else {}
        init, update, _ = streaming_summary(p_bl, self.T - 1, self.dt, **kw)
        Sample = self.S.Sample
        dt = self.dt

        def f_of(u):
            mats = car_matrices(p_bl)
            return lambda x, qq: state_derivative(p_bl, x, u, qq, mats)

        x0 = CarState.zeros((B_dev,), dtype)
        q0 = jnp.zeros((4, B_dev), dtype)
        u0 = jnp.zeros((4, B_dev), dtype)
        acc0 = init(Sample(jnp.zeros((), jnp.int32), x0, u0, q0, f_of(u0)(x0, q0), u0))

        def one_step(x, acc, q0, q1, k):
            x1, dx = rk4_step(f_of(u0), x, q0, q1, dt)
            return x1, update(acc, Sample(k, x, u0, q0, dx, u0))

        ca = jax.jit(one_step).lower(x0, acc0, q0, q0, jnp.asarray(1, jnp.int32)).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        flops = float(ca.get("flops", float("nan"))) / B_dev
        trans = float(ca.get("transcendentals", float("nan"))) / B_dev
        nbytes = float(ca.get("bytes accessed", float("nan"))) / B_dev
        # the compiled rollout itself (public path, sharded like the benchmark)
        B = B_dev * self.n_dev
        q = jnp.zeros((B, 101, 4), dtype)   # the scan body does not depend on the length
        comp = self.jit(lambda q: js.simulate_metrics(car, self.ctrl, q, self.dt, engine="xla", **kw)).lower(q).compile()
        counts = while_body_counts(comp.as_text())
        return dict(flops=flops, transcendentals=trans, bytes=nbytes, kernels=counts)

    def fma_peak(self, prec, B_dev, chains=8, unroll=8, iters=500, reps=7):
        """Elementwise mul+add peak as XLA compiles it: per element ``chains`` independent chains
        of ``y = y*a + b`` (unrolled ``unroll`` times, one fusion per loop iteration) on a (14, B)
        array per device, sharded like the rollout. chains=1 gives the latency-bound figure."""
        jax, jnp = self.jax, self.jnp
        dtype = self.dtypes[prec]
        B = B_dev * self.n_dev

        def kern(x):
            def body(i, x):
                ys = [x * (0.999 - 1e-4 * j) + 1e-3 * (j + 1) for j in range(chains)]
                for _ in range(unroll - 1):
                    ys = [y * (0.999 - 1e-4 * j) + 1e-3 for j, y in enumerate(ys)]
                tot = ys[0]
                for y in ys[1:]:
                    tot = tot + y
                return tot * (1.0 / chains)
            return jax.lax.fori_loop(0, iters, body, x)

        f = jax.jit(lambda x: self.S.batch_sharded(kern, B, x))
        x = jnp.ones((14, B), dtype)
        jax.block_until_ready(f(x))
        ts, _ = timed(lambda: jax.block_until_ready(f(x)), reps)
        return (2 * chains * unroll + chains) * iters * 14 * B / min(ts)

    def loop_overhead(self, prec, B_dev, iters=20000, reps=3):
        """Seconds per iteration of a while loop whose body is one tiny elementwise kernel."""
        jax, jnp = self.jax, self.jnp
        dtype = self.dtypes[prec]
        B = B_dev * self.n_dev

        def kern(x, a, b):
            return jax.lax.fori_loop(0, iters, lambda i, x: x * a + b, x)  # one kernel per iteration

        f = jax.jit(lambda x, a, b: self.S.batch_sharded(kern, B, x, a, b))
        x = jnp.ones((14, B), dtype)
        a, b = jnp.asarray(0.999, dtype), jnp.asarray(0.001, dtype)
        jax.block_until_ready(f(x, a, b))
        ts, _ = timed(lambda: jax.block_until_ready(f(x, a, b)), reps)
        return min(ts) / iters

    def bare_rk4(self, prec, B, duration, reps=5):
        """The numba peer's work (RK4 + sum of squared heave acceleration, exact sqrt damper as the
        peers) written directly in jnp: one (14, B) state array, constants folded in, no metrics.
        Not the library: a reference for what XLA makes of the bare kernel on this machine."""
        jax, jnp, np = self.jax, self.jnp, self.np
        dtype = self.dtypes[prec]
        pd = self.peers_mod.PAPER
        c = {k: float(v) for k, v in pd.items()}
        a, b_, h = c["a"], c["b"], c["l"] / 2
        dt = self.dt

        def corners(y):
            fr, re_ = y[0] - a * y[1], y[0] + b_ * y[1]
            return jnp.stack([fr + h * y[2], fr - h * y[2], re_ + h * y[2], re_ - h * y[2]])

        def f(x, q):
            d = corners(x[0:3]) - x[3:7]
            v = corners(x[7:10]) - x[10:14]
            F = (c["ks"] * d + c["kn"] * d * d * d + c["c1"] * v + c["c2"] * jnp.abs(v)
                 + c["c3"] * jnp.sign(v) * jnp.sqrt(jnp.abs(v)))
            acc = jnp.stack([-(F[0] + F[1] + F[2] + F[3]) / c["m"],
                             (a * (F[0] + F[1]) - b_ * (F[2] + F[3])) / c["Jy"],
                             h * (-F[0] + F[1] - F[2] + F[3]) / c["Jx"]])
            return jnp.concatenate([x[7:14], acc, (F - c["kt"] * (x[3:7] - q)) / c["mu"]])

        def step(carry, qs):
            x, s = carry
            q0, q1 = qs
            qm = 0.5 * (q0 + q1)
            k1 = f(x, q0)
            k2 = f(x + 0.5 * dt * k1, qm)
            k3 = f(x + 0.5 * dt * k2, qm)
            k4 = f(x + dt * k3, q1)
            return (x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), s + k1[7] * k1[7]), None

        def run(qb):
            z = jnp.zeros((14, qb.shape[-1]), qb.dtype)
            (x, s), _ = jax.lax.scan(step, (z, jnp.zeros(qb.shape[-1], qb.dtype)), (qb[:-1], qb[1:]))
            return s + f(x, qb[-1])[7] ** 2

        T = int(round(duration / dt)) + 1
        fn = jax.jit(lambda qb: self.S.batch_sharded(run, B, qb))
        qb = jnp.asarray(np.ascontiguousarray(np.moveaxis(self.q_np(prec, B, T), 0, -1)))
        out = jax.block_until_ready(fn(qb))
        ts, _ = timed(lambda: jax.block_until_ready(fn(qb)), reps)
        sumsq_nb, _ = self.peers_mod.rk4_rollout_numba(self.p, self.q_np(prec, B, T), dt)
        err = rel_err(np.sqrt(np.asarray(out, np.float64) / T), np.sqrt(sumsq_nb.astype(np.float64) / T))
        B_dev = B // self.n_dev if B % self.n_dev == 0 else B
        xz, qz = jnp.zeros((14, B_dev), dtype), jnp.zeros((4, B_dev), dtype)
        ca = jax.jit(step).lower((xz, qz[0]), (qz, qz)).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        kernels = while_body_counts(fn.lower(qb).compile().as_text())
        tn, _ = timed(lambda: self.peers_mod.rk4_rollout_numba(self.p, self.q_np(prec, B, T), dt), reps)
        return dict(step_us=min(ts) / (T - 1) * 1e6, ns_car_step=min(ts) / (T - 1) / B * 1e9,
                    numba_ns_car_step=min(tn) / (T - 1) / B * 1e9, err=err, duration=duration,
                    flops=float(ca.get("flops", float("nan"))) / B_dev,
                    bytes=float(ca.get("bytes accessed", float("nan"))) / B_dev, kernels=kernels)

    def layout_time(self, prec, B, reps=3):
        """Seconds per call that simulate_metrics spends outside its jitted core: ``_batch_setup``
        (parameter casts and the road's (B, T, 4) -> (T, 4, B) transposition, eager)."""
        jax, jnp, js = self.jax, self.jnp, self.js
        car = js.VehicleParams.paper(dtype=self.dtypes[prec])
        q = jnp.asarray(self.q_np(prec, B))
        from jaxsusp.engine.batching import batch_setup
        setup = lambda: jax.block_until_ready(batch_setup(car, self.ctrl, q, None))  # noqa: E731
        setup()
        ts, _ = timed(setup, reps)
        return min(ts)

    def scaling(self, prec, batches, duration, reps=3):
        """Per-step wall time of the kernel variant against the batch (short rollouts)."""
        jax, jnp, js = self.jax, self.jnp, self.js
        car = js.VehicleParams.paper(dtype=self.dtypes[prec])
        T = int(round(duration / self.dt)) + 1
        rows = []
        for B in batches:
            q = jnp.asarray(self.q_np(prec, B, T))
            call = lambda: jax.block_until_ready(  # noqa: E731
                js.simulate_metrics(car, self.ctrl, q, self.dt, weighted=False, bands=()))
            call()
            ts, _ = timed(call, reps)
            rows.append(dict(B=B, step_us=min(ts) / (T - 1) * 1e6, ns_car_step=min(ts) / (T - 1) / B * 1e9))
        return rows


def while_body_counts(hlo_text):
    """Instruction kinds in the largest while-loop body of a compiled HLO module (kernels per step)."""
    comps, cur = {}, None
    for line in hlo_text.splitlines():
        if line and not line.startswith(" "):
            m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
            cur = m.group(1) if m else None
            if cur:
                comps[cur] = []
        elif cur is not None and line.startswith("  "):
            comps[cur].append(line)
    best = {}
    for lines in comps.values():
        for line in lines:
            if " while(" in line:
                m = re.search(r"body=%?([\w.\-]+)", line)
                body = comps.get(m.group(1), []) if m else []
                kinds = {}
                for instr in body:
                    k = re.search(r"= (?:\([^=]*\)|\S+) ([\w\-]+)\(", instr)
                    if k:
                        kinds[k.group(1)] = kinds.get(k.group(1), 0) + 1
                if sum(kinds.values()) > sum(best.values()):
                    best = kinds
    skip = {"get-tuple-element", "constant", "parameter", "tuple", "bitcast"}
    return {k: v for k, v in sorted(best.items()) if k not in skip}


# ---------------------------------------------------------------------------------------------
# main
# ---------------------------------------------------------------------------------------------
def child_main(args):
    """--devices N --jax-only-json PATH: the JAX block only (used for the 1-device figures)."""
    b = Bench(args)
    b.roads()
    res, heave = b.jax_all(lambda s: print(s, flush=True), variants=args.single_device_variants)
    with open(args.jax_only_json, "w") as fh:
        json.dump(dict(results=res, heave={k: v.tolist() for k, v in heave.items()},
                       loadavg=harness.loadavg()), fh)


def main(argv=None):
    args = parse_args(argv)
    set_device_count(args.devices)
    if args.jax_only_json:
        return child_main(args)
    run = harness.Run("rollout", argv, args.kind, dict(
        batch=args.batch, duration=args.duration, dt=args.dt, repeats=args.repeats, devices=args.devices,
        numpy_batch=args.numpy_batch, numpy_duration=args.numpy_duration, road=f"ISO 8608 class {ROAD_CLASS}, "
        f"{SPEED:g} m/s", single_device=not args.no_single_device and args.devices != 1))
    t_start = run.t0
    log = lambda s: print(s, flush=True)  # noqa: E731
    log(f"rollout: batch {args.batch}, {args.duration:g} s, dt {args.dt:g}, repeats {args.repeats}, "
        f"devices {args.devices}; load average {run.load0}")

    b = Bench(args)
    log(f"roads: {max(args.batch)} x ISO 8608 class {ROAD_CLASS}, {SPEED:g} m/s, {args.duration:g} s")
    b.roads()
    b.peers()
    numba_res = {}
    log("numba, round 1")
    b.numba_round(numba_res, log, "round 1")
    log(f"jax, {b.n_dev} devices")
    jax_res, jax_heave = b.jax_all(log)
    log("numba, round 2")
    b.numba_round(numba_res, log, "round 2")
    for r in numba_res.values():
        r["steady"], r["median"] = min(r["times"]), statistics.median(r["times"])
        r["vs"] = r["B"] * (r["T"] - 1) * args.dt / r["steady"]
    log("numpy")
    numpy_res = b.numpy_peer(log)

    # ---- agreement ----
    log("agreement checks")
    checks = []
    B0 = args.batch[0]
    n_chk = min(B0, 256)
    for prec in ("float64", "float32"):
        exact = b.jax_exact(prec, n_chk)
        nb = numba_res[(prec, B0)]["heave"][:n_chk]
        err = rel_err(exact, nb)
        tol = CHECK_RTOL if prec == "float64" else None
        checks.append((f"JAX {prec} (damper_eps off) vs numba {prec}, heave acc RMS, {n_chk} roads x {args.duration:g} s",
                       err, tol))
    for prec in ("float64", "float32"):
        checks.append((f"JAX {prec} (library damper_eps = 3e-5) vs numba {prec}: the regulariser's effect",
                       rel_err(jax_heave[f"{prec}/kernel/{B0}"], numba_res[(prec, B0)]["heave"]), None))
    checks.append(("JAX float32 vs JAX float64 (rounding, library path)",
                   rel_err(jax_heave[f"float32/kernel/{B0}"], jax_heave[f"float64/kernel/{B0}"]), None))
    checks.append(("numba float32 vs numba float64 (rounding)",
                   rel_err(numba_res[("float32", B0)]["heave"], numba_res[("float64", B0)]["heave"]), None))
    for prec in ("float64", "float32"):
        checks.append((f"JAX {prec} 'full' vs 'kernel' variant (same rollout)",
                       rel_err(jax_heave[f"{prec}/full/{B0}"], jax_heave[f"{prec}/kernel/{B0}"]), None))
    for prec in ("float64", "float32"):
        checks.append((f"NumPy {prec} vs numba {prec} ({args.numpy_batch} roads x {args.numpy_duration:g} s)",
                       numpy_res[prec]["err_vs_numba"], CHECK_RTOL if prec == "float64" else None))
    if any(r["diverged"] for r in jax_res):
        checks.append(("JAX diverged elements (must be 0)", float(sum(r["diverged"] for r in jax_res)), 0.0))

    # ---- analysis (in this process) ----
    analysis = None
    if not args.no_analysis:
        log("analysis")
        analysis = {}
        B_dev = max(1, B0 // b.n_dev)
        for prec in ("float32", "float64"):
            a = {}
            for variant in ("kernel", "full"):
                a[variant] = b.step_cost(prec, variant, B_dev)
            a["fma_peak"] = b.fma_peak(prec, B_dev)
            a["chain_peak"] = b.fma_peak(prec, B_dev, chains=1, unroll=64)
            a["bare"] = b.bare_rk4(prec, B0, duration=min(1.0, args.duration))
            a["layout"] = {B: b.layout_time(prec, B) for B in args.batch}
            a["loop_overhead"] = b.loop_overhead(prec, B_dev)
            sb = [B for B in (16, 64, 256) if B < min(args.batch)]
            a["scaling"] = b.scaling(prec, sb, duration=min(0.5 if args.quick else 1.0, args.duration))
            analysis[prec] = a
            log(f"  {prec}: flops/step/car kernel {a['kernel']['flops']:.0f} full {a['full']['flops']:.0f}; "
                f"kernels/step {a['kernel']['kernels']} / {a['full']['kernels']}; mul+add peak {a['fma_peak'] / 1e9:.1f} GFLOP/s; bare {a['bare']}; "
                f"loop overhead {a['loop_overhead'] * 1e6:.2f} us/iter; scaling {a['scaling']}")

    # ---- 1 device (subprocess) ----
    single = None
    if not args.no_single_device and args.devices != 1:
        log("jax, 1 device (subprocess)")
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "one.json")
            cmd = harness.child_command("rollout", [
                "--devices", "1", "--jax-only-json", path, "--batch", *map(str, args.batch), "--duration",
                repr(args.duration), "--dt", repr(args.dt), "--repeats", str(args.repeats),
                "--single-device-variants", *args.single_device_variants])
            subprocess.run(cmd, check=True, env=harness.child_env(), cwd=ROOT)
            single = json.load(open(path))
        for k, h in single["heave"].items():
            checks.append((f"JAX 1 device vs {b.n_dev} devices, {k}", rel_err(h, jax_heave[k]), None))

    meta = run.result()
    text = report(args, b, jax_res, numba_res, numpy_res, single, checks, analysis,
                  dict(meta, total=time.perf_counter() - t_start, road_time=b.road_time))
    print()
    print(text)
    record(run, args, b, jax_res, numba_res, numpy_res, single, checks)
    return run.finish(args.results_dir)


def record(run, args, b, jax_res, numba_res, numpy_res, single, checks):
    """The run's figures, each against numba of the same precision and batch (same run), and its checks."""
    B0 = 1024 if 1024 in args.batch else args.batch[0]
    for r in list(numba_res.values()) + jax_res + (single["results"] if single else []):
        nb = numba_res[(r["prec"], r["B"])]
        devices = r["devices"] if r["impl"] == "numba" else f"{r['devices']} dev"
        name = ("numba prange" if r["impl"] == "numba" else f"simulate_metrics {r['variant']}") + \
            f" {r['prec']} B={r['B']}" + ("" if r["impl"] == "numba" else f" {devices}")
        if r["impl"] == "numba":
            if r["prec"] == "float32":
                run.figure(name, r["vs"], "vehicle-s/s", f"numba prange float64 B={r['B']}",
                           numba_res[("float64", r["B"])]["vs"], batch=r["B"], precision=r["prec"])
            continue
        summary = r["B"] == B0 and r["variant"] in ("kernel", "kernel-xla") and r["devices"] == b.n_dev
        run.figure(name, r["vs"], "vehicle-s/s", f"numba prange {r['prec']} B={r['B']}", nb["vs"], summary=summary,
                   batch=r["B"], precision=r["prec"], variant=r["variant"], devices=r["devices"],
                   compile_s=r.get("compile"), steady_s=r["steady"], median_s=r["median"])
    for prec, r in numpy_res.items():
        run.figure(f"NumPy {prec} B={r['B']} x {args.numpy_duration:g} s", r["vs"], "vehicle-s/s",
                   f"numba prange {prec}, same problem", r["numba_same"], batch=r["B"], precision=prec)
    for name, err, tol in checks:
        run.check(name, err, tol)


def report(args, b, jax_res, numba_res, numpy_res, single, checks, analysis, meta):
    n_dev = b.n_dev
    numba_vs = {k: r["vs"] for k, r in numba_res.items()}
    lines = []
    lines.append(f"## Rollout throughput ({args.kind} run, {meta['date']})")
    lines.append("")
    lines.append(f"Passive car, ISO 8608 class {ROAD_CLASS} roads at {SPEED:g} m/s (the same roads for every "
                 f"implementation), RK4 at dt = {args.dt * 1e3:g} ms, {args.duration:g} s per road "
                 f"({b.T - 1} steps). *vehicle-s/s* = simulated seconds x roads / steady-state wall second. "
                 f"Steady = min of {args.repeats} calls (numba: min of 2 x {args.repeats}, before and after the JAX block); "
                 f"compile = first call - steady. Ratios are to numba of the same precision and batch measured in "
                 f"this run; the last column is to numba float64.")
    lines.append("")
    rows = []

    def add(r, devices, ratio_key_prec):
        nb = numba_vs[(ratio_key_prec, r["B"])]
        nb64 = numba_vs[("float64", r["B"])]
        rows.append([r["impl"], r["prec"], r["variant"], r["B"], devices, fmt_s(r.get("compile")),
                     fmt_s(r["steady"]), fmt_s(r["median"]), f"{r['vs']:,.0f}", f"{r['vs'] / nb:.2f}",
                     f"{r['vs'] / nb64:.2f}"])

    for B in args.batch:
        for prec in ("float64", "float32"):
            add(numba_res[(prec, B)], numba_res[(prec, B)]["devices"], prec)
        for prec in ("float64", "float32"):
            for variant in b.variants:
                for r in jax_res:
                    if (r["B"], r["prec"], r["variant"]) == (B, prec, variant):
                        add(r, f"{n_dev} dev", prec)
                if single:
                    for r in single["results"]:
                        if (r["B"], r["prec"], r["variant"]) == (B, prec, variant):
                            add(r, "1 dev", prec)
    lines.append(md_table(["impl", "precision", "variant", "batch", "devices / threads", "compile s",
                           "steady s", "median s", "vehicle-s/s", "x numba (same prec)", "x numba f64"], rows))
    lines.append("")
    # NumPy
    nrows = []
    for prec in ("float64", "float32"):
        r = numpy_res[prec]
        nrows.append([prec, f"{r['B']} x {args.numpy_duration:g} s", fmt_s(r["steady"]), f"{r['vs']:,.0f}",
                      f"{r['numba_same']:,.0f}", f"{r['ratio']:.3f}"])
    lines.append("NumPy vectorised RK4 peer (one thread of NumPy calls; min of "
                 f"{max(1, min(2, args.repeats))}), on a prefix of the same roads, with numba timed on that same prefix:")
    lines.append("")
    lines.append(md_table(["precision", "problem", "steady s", "vehicle-s/s", "numba, same problem", "x numba"], nrows))
    lines.append("")
    # sharding speed-up
    if single:
        srows = []
        for r in jax_res:
            for s in single["results"]:
                if (r["B"], r["prec"], r["variant"]) == (s["B"], s["prec"], s["variant"]):
                    srows.append([r["prec"], r["variant"], r["B"], fmt_s(s["steady"]), fmt_s(r["steady"]),
                                  f"{s['steady'] / r['steady']:.2f}"])
        lines.append(f"Sharding speed-up, JAX steady time on 1 device (subprocess run right after) vs {n_dev} devices:")
        lines.append("")
        lines.append(md_table(["precision", "variant", "batch", "1 dev s", f"{n_dev} dev s", "speed-up"], srows))
        lines.append("")
    # targets
    B0 = 1024 if 1024 in args.batch else args.batch[0]
    lines.append(f"Targets (batch {B0}, {n_dev} devices):")
    lines.append("")
    for variant in b.variants:
        r32 = next(r for r in jax_res if (r["B"], r["prec"], r["variant"]) == (B0, "float32", variant))
        r64 = next(r for r in jax_res if (r["B"], r["prec"], r["variant"]) == (B0, "float64", variant))
        x32_32 = r32["vs"] / numba_vs[("float32", B0)]
        x32_64 = r32["vs"] / numba_vs[("float64", B0)]
        x64 = r64["vs"] / numba_vs[("float64", B0)]
        lines.append(f"- `{variant}`: JAX float32 = **{x32_32:.2f}x numba float32**, **{x32_64:.2f}x numba float64** "
                     f"(target >= 3x: {'met' if max(x32_32, x32_64) >= 3 else 'MISSED'}"
                     f"{'' if max(x32_32, x32_64) < 3 else ' vs ' + ('numba float32' if x32_32 >= 3 else 'numba float64')}); "
                     f"JAX float64 = **{x64:.2f}x numba float64** (target > 1x: {'met' if x64 > 1 else 'MISSED'}).")
    lines.append("")
    # checks
    lines.append("Agreement (max over roads of the relative difference of the RMS heave acceleration):")
    lines.append("")
    crow = []
    for name, err, tol in checks:
        status = "" if tol is None else ("pass" if err <= tol else "**FAIL**")
        crow.append([name, f"{err:.2e}", "" if tol is None else f"{tol:g}", status])
    lines.append(md_table(["comparison", "max rel diff", "required", ""], crow))
    lines.append("")
    # analysis
    if analysis:
        B0 = args.batch[0]
        nsteps = b.T - 1
        lines.append(f"Where the time goes (batch {B0} on {n_dev} devices, {max(1, B0 // n_dev)} cars per device; "
                     "per car-step = per car per RK4 step):")
        lines.append("")
        arows = []
        for prec, a in analysis.items():
            rk = next(r for r in jax_res if (r["B"], r["prec"], r["variant"]) == (B0, prec, "kernel"))
            rf = next(r for r in jax_res if (r["B"], r["prec"], r["variant"]) == (B0, prec, "full"))
            car_steps = B0 * nsteps
            ach_k = a["kernel"]["flops"] * car_steps / rk["steady"]
            ach_f = a["full"]["flops"] * car_steps / rf["steady"]
            nb = numba_res[(prec, B0)]
            nk, nkf = sum(a["kernel"]["kernels"].values()), sum(a["full"]["kernels"].values())
            arows.append([prec,
                          f"{a['kernel']['flops']:.0f} / {a['full']['flops']:.0f}",
                          f"{a['kernel']['transcendentals']:.0f}",
                          f"{a['kernel']['bytes']:.0f} / {a['full']['bytes']:.0f}",
                          f"{nk} / {nkf}",
                          f"{rk['steady'] / nsteps * 1e6:.1f} / {rf['steady'] / nsteps * 1e6:.1f}",
                          f"{rk['steady'] / car_steps * 1e9:.1f} / {rf['steady'] / car_steps * 1e9:.1f}",
                          f"{a['bare']['ns_car_step']:.1f}",
                          f"{nb['steady'] / car_steps * 1e9:.1f}",
                          f"{ach_k / 1e9:.1f} / {ach_f / 1e9:.1f}",
                          f"{a['fma_peak'] / 1e9:.0f} / {a['chain_peak'] / 1e9:.0f}",
                          f"{100 * ach_k / a['fma_peak']:.0f}% / {100 * ach_f / a['fma_peak']:.0f}%"])
        lines.append(md_table(["precision", "flops / car-step (kernel / full)", "rsqrt / car-step",
                               "bytes accessed / car-step (kernel / full)", "kernels / step (kernel / full)",
                               "us / step (kernel / full)", "JAX ns / car-step (kernel / full)",
                               "bare jnp RK4 ns / car-step", "numba ns / car-step",
                               "achieved GFLOP/s (kernel / full)", "mul+add peak GFLOP/s (8 chains / 1 chain)",
                               "of peak (kernel / full)"], arows))
        lines.append("")
        for prec, a in analysis.items():
            lines.append(f"- {prec}: kernels per step in the compiled scan body: `kernel` {a['kernel']['kernels']}, "
                         f"`full` {a['full']['kernels']}; a while loop with one tiny elementwise kernel per "
                         f"iteration costs {a['loop_overhead'] * 1e6:.2f} us per iteration; the bare jnp RK4 "
                         f"(numba's work: RK4 + heave sum of squares, {a['bare']['duration']:g} s rollouts, "
                         f"{a['bare']['flops']:.0f} flops and {a['bare']['bytes']:.0f} bytes per car-step, "
                         f"scan body {a['bare']['kernels']}) runs "
                         f"{a['bare']['step_us']:.1f} us / step, {a['bare']['numba_ns_car_step'] / a['bare']['ns_car_step']:.2f}x "
                         f"numba on the same problem (agrees with numba to {a['bare']['err']:.1e}); at the mul+add "
                         f"peak its flops would take {a['bare']['flops'] / a['fma_peak'] * 1e9:.1f} ns / car-step.")
        lines.append("")
        lrows = []
        for B in args.batch:
            row = [B]
            for prec in ("float32", "float64"):
                rk = next(r for r in jax_res if (r["B"], r["prec"], r["variant"]) == (B, prec, "kernel"))
                lt = analysis[prec]["layout"][B]
                row += [f"{lt:.3f}", f"{100 * lt / rk['steady']:.0f}%"]
            lrows.append(row)
        lines.append("Part of each `simulate_metrics` call spent outside the compiled rollout, in `_batch_setup` "
                     "(eager parameter casts and the road's (B, T, 4) -> (T, 4, B) transposition), min of 3, and its "
                     "share of the `kernel` steady time:")
        lines.append("")
        lines.append(md_table(["batch", "f32 s", "f32 share", "f64 s", "f64 share"], lrows))
        lines.append("")
        lines.append(f"Per-step wall time of the `kernel` variant against the batch ({n_dev} devices; "
                     f"small batches from {min(1.0, args.duration):g} s rollouts, the others from the main table):")
        lines.append("")
        srows = []
        sc = {prec: {row["B"]: row for row in a["scaling"]} for prec, a in analysis.items()}
        for B in sorted(set(sc["float32"]) | set(args.batch)):
            row = [B]
            for prec in ("float32", "float64"):
                if B in sc[prec]:
                    us, ns = sc[prec][B]["step_us"], sc[prec][B]["ns_car_step"]
                else:
                    r = next(r for r in jax_res if (r["B"], r["prec"], r["variant"]) == (B, prec, "kernel"))
                    us = r["steady"] / nsteps * 1e6
                    ns = us * 1e3 / B
                row += [f"{us:.1f}", f"{ns:.1f}"]
            for prec in ("float32", "float64"):
                nb = numba_res.get((prec, B))
                row.append(f"{nb['steady'] / nsteps / B * 1e9:.1f}" if nb else "")
            srows.append(row)
        lines.append(md_table(["batch", "JAX f32 us/step", "JAX f32 ns/car-step", "JAX f64 us/step",
                               "JAX f64 ns/car-step", "numba f32 ns/car-step", "numba f64 ns/car-step"], srows))
        lines.append("")
        lines.append("`kernel` and `full` are the default engine, which runs the passive car on the fused native "
                     "kernel (`jaxsusp.native`): their achieved GFLOP/s count the same arithmetic (the XLA step's "
                     "flops below) per native second. Kernels per step and the `_batch_setup` share are the XLA "
                     "engine's (the native path reads the road in the caller's (B, T, 4) layout, no transposition).")
        lines.append("")
        lines.append("flops, rsqrt and bytes are XLA's `cost_analysis()` of one jitted step (the library's "
                     "`rk4_step` + `state_derivative` + the `streaming_summary` update, per-device batch) divided "
                     "by the cars (the compiled rollout's own `cost_analysis()` counts the scan body once, not per "
                     "step). Kernels per step: instructions of the compiled scan body (HLO text) other than "
                     "tuple plumbing. mul+add peak: `y = y*a + b` in a `fori_loop`, 8 independent chains x 8 per "
                     "element (throughput) or 1 chain x 64 (latency), on a (14, B) array per device, sharded like "
                     "the rollout; XLA:CPU does not contract mul+add into FMA without fast-math, so this is the "
                     "elementwise ceiling of XLA's own code, below the chip's FMA peak.")
        lines.append("")
    lines.append(f"Command `{meta['command']}`; wall {meta['total']:.0f} s (roads {meta['road_time']:.1f} s); "
                 f"machine, versions and commit in the JSON result.")
    if meta["load"]["noisy"]:
        lines.append("")
        lines.append(f"**Noisy machine:** other processes used {meta['load']['other_cpus']:.2f} of the {os.cpu_count()} CPUs "
                     f"on average during this run: absolute figures "
                     "are unreliable, the in-run ratios less so (numba is timed before and after the JAX block).")
    return "\n".join(lines) + "\n"


