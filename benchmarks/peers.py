"""Peer implementations of the full-car RK4 rollout for speed comparison with jaxsusp.

- ``rk4_rollout_numba(p, q, dt)``: numba, ``parallel=True``, ``prange`` over the batch, each
  car's 14 states in local scalars with the time loop inside the prange loop.
- ``rk4_rollout_numpy(p, q, dt, u=None)``: plain vectorised NumPy (batch-last state); it
  lives in ``tests/reference_model.py`` (single copy) and is re-exported here.
- ``pipeline_numba(p, road, filters, n_steps, dt, k0, seed)``: the sweep pipeline's whole work in
  numba, as a user would write it: each car's road drawn inside its time loop (numba's
  ``np.random.standard_normal``, seeded per car, through the same OU recursion and rear-wheel delay
  as ``jaxsusp.road.ISO8608Stream``), the same RK4, and every statistic that
  ``jaxsusp.simulate_metrics`` accumulates for the passive car (sums of squares and peaks of the
  body accelerations, suspension and tyre deflections, tyre-lift counts, divergence flags, and the
  ISO 2631 weighting and band filters as the same biquad chains).

Both use the same convention: q (B, T, 4) road samples at t_k = k*dt, linearly
interpolated inside each of the T-1 RK4 steps (stages 2 and 3 see (q_k + q_{k+1})/2,
stage 4 sees q_{k+1}); the body accelerations are those at the T sample times (the first
RK4 stage of each step, plus one evaluation at the end).

``python3 -m benchmarks peers`` measures the two against each other (vehicle-seconds simulated per
wall-second, NumPy as a ratio to numba on the same synthetic road, same run).
"""
from __future__ import annotations

import math
import os
import sys

import numpy as np

_TESTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "tests")
if _TESTS not in sys.path:
    sys.path.insert(0, os.path.abspath(_TESTS))

from reference_model import PAPER, PARAM_ORDER, params_tuple, rk4_rollout_numpy  # noqa: E402

import numba  # noqa: E402

__all__ = ["rk4_rollout_numba", "rk4_rollout_numpy", "pipeline_numba", "PAPER", "PARAM_ORDER", "params_tuple"]


@numba.njit(inline="always", fastmath=False, cache=False)
def _f(s, q1, q2, q3, q4, c):
    """dx/dt for one car; s is a 14-tuple of states, c the constants tuple (same dtype).

    The damper's sqrt term is written copysign(sqrt(|v|), v): the same value as
    sqrt(|v|)*sign(v) for every v (bit for bit, v = 0 included up to the sign of zero),
    branch-free, and measured 1.3-1.4x faster here than np.sign."""
    ks, kn, kt, c1, c2, c3, h, a, b, inv_m, inv_jy, inv_jx, inv_mu = c
    z, th, ph, u1, u2, u3, u4, dz, dth, dph, du1, du2, du3, du4 = s

    d1 = z - a * th + h * ph - u1
    d2 = z - a * th - h * ph - u2
    d3 = z + b * th + h * ph - u3
    d4 = z + b * th - h * ph - u4
    v1 = dz - a * dth + h * dph - du1
    v2 = dz - a * dth - h * dph - du2
    v3 = dz + b * dth + h * dph - du3
    v4 = dz + b * dth - h * dph - du4

    F1 = ks * d1 + kn * d1 * d1 * d1 + c1 * v1 + c2 * abs(v1) + c3 * math.copysign(math.sqrt(abs(v1)), v1)
    F2 = ks * d2 + kn * d2 * d2 * d2 + c1 * v2 + c2 * abs(v2) + c3 * math.copysign(math.sqrt(abs(v2)), v2)
    F3 = ks * d3 + kn * d3 * d3 * d3 + c1 * v3 + c2 * abs(v3) + c3 * math.copysign(math.sqrt(abs(v3)), v3)
    F4 = ks * d4 + kn * d4 * d4 * d4 + c1 * v4 + c2 * abs(v4) + c3 * math.copysign(math.sqrt(abs(v4)), v4)

    ddz = -(F1 + F2 + F3 + F4) * inv_m
    ddth = (a * (F1 + F2) - b * (F3 + F4)) * inv_jy
    ddph = h * (-F1 + F2 - F3 + F4) * inv_jx
    ddu1 = (F1 - kt * (u1 - q1)) * inv_mu
    ddu2 = (F2 - kt * (u2 - q2)) * inv_mu
    ddu3 = (F3 - kt * (u3 - q3)) * inv_mu
    ddu4 = (F4 - kt * (u4 - q4)) * inv_mu
    return (dz, dth, dph, du1, du2, du3, du4, ddz, ddth, ddph, ddu1, ddu2, ddu3, ddu4)


@numba.njit(inline="always", fastmath=False, cache=False)
def _axpy(x, w, k):
    """x + w*k for 14-tuples."""
    return (x[0] + w * k[0], x[1] + w * k[1], x[2] + w * k[2], x[3] + w * k[3],
            x[4] + w * k[4], x[5] + w * k[5], x[6] + w * k[6], x[7] + w * k[7],
            x[8] + w * k[8], x[9] + w * k[9], x[10] + w * k[10], x[11] + w * k[11],
            x[12] + w * k[12], x[13] + w * k[13])


@numba.njit(inline="always", fastmath=False, cache=False)
def _combine(x, w, k1, k2, k3, k4):
    """x + w*(k1 + 2 k2 + 2 k3 + k4) for 14-tuples (w = dt/6)."""
    return (x[0] + w * (k1[0] + (k2[0] + k2[0]) + (k3[0] + k3[0]) + k4[0]),
            x[1] + w * (k1[1] + (k2[1] + k2[1]) + (k3[1] + k3[1]) + k4[1]),
            x[2] + w * (k1[2] + (k2[2] + k2[2]) + (k3[2] + k3[2]) + k4[2]),
            x[3] + w * (k1[3] + (k2[3] + k2[3]) + (k3[3] + k3[3]) + k4[3]),
            x[4] + w * (k1[4] + (k2[4] + k2[4]) + (k3[4] + k3[4]) + k4[4]),
            x[5] + w * (k1[5] + (k2[5] + k2[5]) + (k3[5] + k3[5]) + k4[5]),
            x[6] + w * (k1[6] + (k2[6] + k2[6]) + (k3[6] + k3[6]) + k4[6]),
            x[7] + w * (k1[7] + (k2[7] + k2[7]) + (k3[7] + k3[7]) + k4[7]),
            x[8] + w * (k1[8] + (k2[8] + k2[8]) + (k3[8] + k3[8]) + k4[8]),
            x[9] + w * (k1[9] + (k2[9] + k2[9]) + (k3[9] + k3[9]) + k4[9]),
            x[10] + w * (k1[10] + (k2[10] + k2[10]) + (k3[10] + k3[10]) + k4[10]),
            x[11] + w * (k1[11] + (k2[11] + k2[11]) + (k3[11] + k3[11]) + k4[11]),
            x[12] + w * (k1[12] + (k2[12] + k2[12]) + (k3[12] + k3[12]) + k4[12]),
            x[13] + w * (k1[13] + (k2[13] + k2[13]) + (k3[13] + k3[13]) + k4[13]))


@numba.njit(parallel=True, fastmath=False, cache=False)
def _rk4_kernel(q, x0, c, hh):
    """q (B, T, 4), x0 (B, 14), c constants tuple, hh = (dt, dt/2, dt/6, 1/2): all q.dtype."""
    B, T, _ = q.shape
    dt, h2, h6, half = hh
    sumsq = np.zeros(B, dtype=q.dtype)
    xf = np.empty((B, 14), dtype=q.dtype)
    for i in numba.prange(B):
        x = (x0[i, 0], x0[i, 1], x0[i, 2], x0[i, 3], x0[i, 4], x0[i, 5], x0[i, 6],
             x0[i, 7], x0[i, 8], x0[i, 9], x0[i, 10], x0[i, 11], x0[i, 12], x0[i, 13])
        acc = sumsq[i]
        a1, a2, a3, a4 = q[i, 0, 0], q[i, 0, 1], q[i, 0, 2], q[i, 0, 3]
        for k in range(T - 1):
            b1, b2, b3, b4 = q[i, k + 1, 0], q[i, k + 1, 1], q[i, k + 1, 2], q[i, k + 1, 3]
            m1, m2, m3, m4 = half * (a1 + b1), half * (a2 + b2), half * (a3 + b3), half * (a4 + b4)
            k1 = _f(x, a1, a2, a3, a4, c)
            acc += k1[7] * k1[7]
            k2 = _f(_axpy(x, h2, k1), m1, m2, m3, m4, c)
            k3 = _f(_axpy(x, h2, k2), m1, m2, m3, m4, c)
            k4 = _f(_axpy(x, dt, k3), b1, b2, b3, b4, c)
            x = _combine(x, h6, k1, k2, k3, k4)
            a1, a2, a3, a4 = b1, b2, b3, b4
        kl = _f(x, a1, a2, a3, a4, c)
        acc += kl[7] * kl[7]
        sumsq[i] = acc
        for j in range(14):
            xf[i, j] = x[j]
    return sumsq, xf


def _constants(p, dtype):
    pd = p if isinstance(p, dict) else dict(zip(PARAM_ORDER, p))
    ft = np.dtype(dtype).type
    return tuple(ft(v) for v in (pd["ks"], pd["kn"], pd["kt"], pd["c1"], pd["c2"], pd["c3"],
                                 pd["l"] / 2, pd["a"], pd["b"], 1 / pd["m"], 1 / pd["Jy"],
                                 1 / pd["Jx"], 1 / pd["mu"]))


def rk4_rollout_numba(p_tuple, q, dt, x0=None):
    """Passive full car, fixed-step RK4, numba-parallel over the batch.

    p_tuple: parameters as a tuple in PARAM_ORDER (m, mu, ks, kn, kt, c1, c2, c3, l, Jx, Jy,
             a, b) or a dict like PAPER.
    q: (B, T, 4) float64 or float32 road samples every dt; the computation runs in q's dtype.
    x0: optional (B, 14) or (14,) initial state (default rest).
    Returns (sum over the T sample times of the squared body heave acceleration (B,),
             final states (B, 14)), both in q's dtype.
    """
    q = np.asarray(q)
    if q.dtype not in (np.float32, np.float64):
        q = q.astype(np.float64)
    q = np.ascontiguousarray(q)
    ft = q.dtype.type
    B = q.shape[0]
    x0a = np.zeros((B, 14), dtype=q.dtype)
    if x0 is not None:
        x0a[...] = np.asarray(x0, dtype=q.dtype)
    hh = (ft(dt), ft(dt / 2), ft(dt / 6), ft(0.5))
    return _rk4_kernel(q, x0a, _constants(p_tuple, q.dtype), hh)


@numba.njit(parallel=True, fastmath=False, cache=False)
def _pipeline_kernel(c, static, ou, whole, frac, H, n_steps, k0, hh, sos, chains, quartic, n_rows, seed, div):
    """One call of the sweep pipeline for B cars (batch-first accumulators (B, n_rows))."""
    B = ou.shape[0]
    dt, h2, h6, half = hh
    zero, one = dt - dt, half + half
    acc = np.zeros((B, n_rows), dtype=ou.dtype)
    bad = np.full(B, -1, dtype=np.int32)
    nsec = sos.shape[0]
    nch = chains.shape[0]
    kt = c[2]
    h, a_, b_ = c[6], c[7], c[8]
    for i in numba.prange(B):
        np.random.seed(seed + i)
        a, b, fr = ou[i, 0], ou[i, 1], frac[i]
        g = one - fr
        ring = np.zeros((H, 2), dtype=ou.dtype)
        fz = np.zeros((nsec, 2), dtype=ou.dtype)
        xi = np.zeros(2, dtype=ou.dtype)           # the draws in the working precision
        l0 = zero
        l1 = zero
        x = (zero, zero, zero, zero, zero, zero, zero, zero, zero, zero, zero, zero, zero, zero)
        q = (zero, zero, zero, zero)
        qn = q
        for k in range(n_steps + 1):
            on = one if k >= k0 else zero
            if k < n_steps:            # the road at the next sample, drawn here
                xi[0] = np.random.standard_normal()
                xi[1] = np.random.standard_normal()
                l0 = a * l0 + b * xi[0]
                l1 = a * l1 + b * xi[1]
                slot = (k + 1) % H
                ring[slot, 0] = l0
                ring[slot, 1] = l1
                s0 = slot - whole[i]
                if s0 < 0:
                    s0 += H
                s1 = s0 - 1 if s0 > 0 else H - 1
                qn = (l0, l1, g * ring[s0, 0] + fr * ring[s1, 0], g * ring[s0, 1] + fr * ring[s1, 1])
            k1 = _f(x, q[0], q[1], q[2], q[3], c)
            # statistics of this sample
            ok = True
            for j in range(14):
                ok = ok and abs(x[j]) <= div[1]
            for j in range(3):
                v = k1[7 + j]
                acc[i, j] += on * v * v
                acc[i, 3 + j] = max(acc[i, 3 + j], on * abs(v))
            for w in range(4):
                sgn_a = -a_ if w < 2 else b_
                sgn_h = h if w % 2 == 0 else -h
                d = x[0] + sgn_a * x[1] + sgn_h * x[2] - x[3 + w]
                zt = x[3 + w] - q[w]
                acc[i, 6 + w] += on * d * d
                acc[i, 10 + w] = max(acc[i, 10 + w], on * abs(d))
                acc[i, 14 + w] += on * zt * zt
                acc[i, 18 + w] = max(acc[i, 18 + w], on * abs(zt))
                if kt * zt > static[i, w]:
                    acc[i, 22 + w] += on
                ok = ok and abs(d) < div[0]
            if bad[i] < 0 and not ok:
                bad[i] = k
            # the ISO 2631 weighting and band filters of the body accelerations (biquad chains)
            for ch in range(nch):
                y = k1[7 + chains[ch, 0]]
                for sct in range(chains[ch, 1], chains[ch, 2]):
                    out = sos[sct, 0] * y + fz[sct, 0]
                    fz[sct, 0] = sos[sct, 1] * y - sos[sct, 3] * out + fz[sct, 1]
                    fz[sct, 1] = sos[sct, 2] * y - sos[sct, 4] * out
                    y = out
                acc[i, chains[ch, 3]] += on * y * y
                if ch == quartic[0]:
                    acc[i, quartic[1]] += on * (y * y) * (y * y)
            if k == n_steps:
                break
            m1, m2 = half * (q[0] + qn[0]), half * (q[1] + qn[1])
            m3, m4 = half * (q[2] + qn[2]), half * (q[3] + qn[3])
            k2 = _f(_axpy(x, h2, k1), m1, m2, m3, m4, c)
            k3 = _f(_axpy(x, h2, k2), m1, m2, m3, m4, c)
            k4 = _f(_axpy(x, dt, k3), qn[0], qn[1], qn[2], qn[3], c)
            x = _combine(x, h6, k1, k2, k3, k4)
            q = qn
    return acc, bad


def pipeline_numba(p, road, filters, n_steps, dt, k0, seed=0, dtype=np.float64):
    """The passive car's sweep pipeline in numba: roads drawn in the loop, RK4, every statistic.

    p: parameters (a tuple in PARAM_ORDER or a dict like PAPER); road: dict of numpy arrays
    ``a``, ``b`` (B,) (the OU recursion q[k+1] = a q[k] + b xi), ``whole`` (B,) int and ``frac``
    (B,) (the rear wheels' delay in samples), ``history`` (ring length), as
    ``jaxsusp.road.ISO8608Stream`` defines them; filters: ``(sos (NSEC, 5), chains (NCH, 4), quartic
    chain, quartic row, n_rows)``, the biquad chains of ``jaxsusp.native`` (b0 b1 b2 a1 a2 per
    section; signal, first and end section, accumulator row per chain); k0: warm-up samples.
    Returns (accumulators (B, n_rows), first diverged sample (B,), -1 if none), rows as
    ``jaxsusp.native.ROWS``."""
    ft = np.dtype(dtype).type
    pd = p if isinstance(p, dict) else dict(zip(PARAM_ORDER, p))
    c = _constants(pd, dtype)
    g = pd.get("g", 9.81)
    m, mu, a, b = pd["m"], pd["mu"], pd["a"], pd["b"]
    front, rear = m * g * b / (a + b) / 2, m * g * a / (a + b) / 2
    B = len(road["a"])
    static = np.tile(np.asarray([front + mu * g, front + mu * g, rear + mu * g, rear + mu * g], dtype), (B, 1))
    ou = np.stack([road["a"], road["b"]], 1).astype(dtype)
    sos, chains, quartic, qrow, n_rows = filters
    hh = (ft(dt), ft(dt / 2), ft(dt / 6), ft(0.5))
    return _pipeline_kernel(c, static, ou, np.asarray(road["whole"], np.int64), np.asarray(road["frac"], dtype),
                            int(road["history"]), int(n_steps), int(k0), hh, np.asarray(sos, dtype),
                            np.asarray(chains, np.int64), (int(quartic), int(qrow)), int(n_rows), int(seed),
                            (ft(road.get("div_deflection", 1.0)), np.finfo(dtype).max))


def _throughput(B=1024, seconds=2.0, dt=1e-3, repeats=3, numpy_too=True):
    """{(impl, dtype name): vehicle-s/s} on a synthetic random-walk road, min of ``repeats`` (NumPy: one fewer)."""
    from .harness import best_of
    rng = np.random.default_rng(0)
    T = int(round(seconds / dt)) + 1
    # a rough, smooth-ish random road: cumulative sum of noise, a few cm
    base = np.cumsum(rng.standard_normal((B, T, 4)), axis=1) * 2e-4
    p = params_tuple(PAPER)
    out = {}
    for dtype in (np.float64, np.float32):
        q = base.astype(dtype)
        rk4_rollout_numba(p, q[:2, :5], dt)              # compile for this dtype
        out[("numba", np.dtype(dtype).name)] = B * seconds / best_of(lambda: rk4_rollout_numba(p, q, dt), repeats,
                                                                     warmup=False)
        if numpy_too:
            out[("numpy", np.dtype(dtype).name)] = B * seconds / best_of(lambda: rk4_rollout_numpy(p, q, dt),
                                                                         max(1, repeats - 1), warmup=False)
    return out


def main(argv=None):
    """``python3 -m benchmarks peers``: numba ``prange`` against vectorised NumPy, float64 and float32."""
    import argparse

    from . import harness
    ap = argparse.ArgumentParser(prog="python3 -m benchmarks peers", description=main.__doc__)
    ap.add_argument("--batch", type=int, default=None, help="cars (default 1024; quick 64)")
    ap.add_argument("--seconds", type=float, default=None, help="simulated seconds per car (default 2; quick 0.2)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls, min reported (default 3; quick 2)")
    harness.add_common(ap)
    a = ap.parse_args(argv)
    kind = harness.fill_defaults(a, dict(batch=1024, seconds=2.0, repeats=3), dict(batch=64, seconds=0.2, repeats=2))
    run = harness.Run("peers", argv, kind, dict(batch=a.batch, seconds=a.seconds, dt=1e-3, repeats=a.repeats,
                                                 numba_threads=numba.get_num_threads(),
                                                 road="synthetic random walk"))
    print(f"numba {numba.__version__}, threads {numba.get_num_threads()}, cpus {os.cpu_count()}", flush=True)
    t = _throughput(a.batch, a.seconds, 1e-3, a.repeats)
    for (impl, prec), v in t.items():
        print(f"{impl:6s} {prec:8s} {v:12.1f} vehicle-s / wall-s  (B={a.batch}, {a.seconds:g} s, dt=1e-3)")
    for prec in ("float64", "float32"):
        run.figure(f"numba {prec}", t[("numba", prec)], "vehicle-s/s", "numba float64", t[("numba", "float64")],
                   summary=prec == "float32", precision=prec)
        run.figure(f"NumPy {prec}", t[("numpy", prec)], "vehicle-s/s", f"numba {prec}", t[("numba", prec)],
                   summary=True, precision=prec)
    return run.finish(a.results_dir)
