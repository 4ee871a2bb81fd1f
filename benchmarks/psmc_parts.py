"""The PSMC law's parts in the native kernel, each timed alone on one tile, against the RK4 step.

The float64 PSMC pipeline spends most of its extra time (against the passive car) in two functions of
``jaxsusp/_native/rollout.cc``: ``psmc_fuzzy5`` (the fuzzy estimator: 30 memberships, 3 x 25 rules
and their adaptive law per car and control instant) and ``psmc_update`` (the nominal model, the
sliding variables, the law; it calls ``psmc_fuzzy5``). A pipeline run on a shared machine moves by 10-40 %,
too much to see a 3 % change in one function. This script compiles a small C++ program that
``#include``\\ s the kernel's source, with the kernel's compiler flags, and calls each function
``--calls`` times on one tile of ``TILE`` cars with fixed inputs:

- ``tile_sample`` (the passive car's RK4 step with its derivative: the peer, one per sample),
- ``psmc_fuzzy5``,
- ``psmc_update`` (with ``psmc_fuzzy5`` inside; "law only" = the difference),

in nanoseconds per car, alternated ``--rounds`` times (min reported), and each controller part as a
multiple of the RK4 step measured in the same run. ``--against REV`` builds the same program from
the kernel at a git revision too (``git show REV:jaxsusp/_native/...``) and alternates the two, for
an A/B of a kernel change. The inputs are plausible, not a simulation: a timing, not a check (the
tests check the kernel). The rows are on cache lines (64-byte aligned), as the kernel's tiles have
them, for both builds of an A/B: with malloc's alignment, which differs from one process
to the next, a kernel timed 7-9 % slower with its rows 16 bytes off a line. The weights' bound M0 is
far above their norm, as the article's M0 = 10 is in a run: kernels that carry a bound of the norm
(``SC_WB``) skip the squared norm there, as they do in the pipeline.

Usage::

    python3 -m benchmarks psmc-parts                  # float64 and float32, the working tree
    python3 -m benchmarks psmc-parts --against HEAD~1 --precisions float64
    python3 -m benchmarks psmc-parts --uniform        # the variant for lanes sharing their constants

Writes its figures (each part against the RK4 step of the same build, same run; with ``--against``,
the working tree's parts against the revision's) to ``benchmarks/results/psmc-parts-<stamp>.json``.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import tempfile

from . import harness
from .harness import ROOT

HARNESS = r"""
#include "rollout.cc"
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <new>
#include <vector>

// the rows on cache lines, as the kernel's tiles have them (rollout.cc: Rows): malloc's 16-byte alignment
// made the same kernel 7-9 % slower in some processes than in others
template <typename T>
struct HarnessLines {
  using value_type = T;
  HarnessLines() = default;
  template <typename U>
  HarnessLines(const HarnessLines<U>&) {}
  T* allocate(std::size_t n) { return static_cast<T*>(::operator new(n * sizeof(T), std::align_val_t(64))); }
  void deallocate(T* p, std::size_t) { ::operator delete(p, std::align_val_t(64)); }
  template <typename U>
  bool operator==(const HarnessLines<U>&) const { return true; }
  template <typename U>
  bool operator!=(const HarnessLines<U>&) const { return false; }
};
template <typename T>
using HarnessRows = std::vector<T, HarnessLines<T>>;

template <typename T>
static double per_car_ns(long calls, int which) {
  const int n = 5, ncp = PS_CEN + 12 * n + 8;
  HarnessRows<T> Cp(ncp * TILE), S((PSS_W + 3 * n * n) * TILE), Z((SC_N + 4) * TILE), X(NX * TILE), U(4 * TILE),
      P(NC * TILE), a3(3 * TILE), d4(4 * TILE), v4(4 * TILE), zt4(4 * TILE), qa(4 * TILE), qb(4 * TILE);
  HarnessRows<int32_t> fin(TILE);
  unsigned s = 12345u;
  auto u = [&s]() { s = s * 1664525u + 1013904223u; return T(s >> 8) / T(1 << 24) * T(2) - T(1); };
  for (auto& v : Cp) v = T(0.1) * u();
  for (int r = 0; r < 6; r++)
    for (int k = 0; k < n; k++)
      for (int j = 0; j < TILE; j++) {
        Cp[(PS_CEN + r * n + k) * TILE + j] = T(-1.0 + 0.5 * k);          // the article's uniform sets
        Cp[(PS_CEN + 6 * n + r * n + k) * TILE + j] = T(1.0 / 0.3);
      }
  for (int j = 0; j < TILE; j++) {
    Cp[PS_M0 * TILE + j] = T(1e6); Cp[PS_RATE * TILE + j] = T(0.1);
    Cp[PS_UMAX * TILE + j] = T(3000); Cp[PS_OM * TILE + j] = T(10); Cp[PS_ZETA * TILE + j] = T(0.7);
#ifdef JAXSUSP_RECIPROCALS   // T = 0.01 s and eps = 0.05, as the kernel's rows hold them
    Cp[PS_IT * TILE + j] = T(1 / 0.01);
    for (int o = 0; o < 3; o++) Cp[(PS_IEPS + o) * TILE + j] = T(1 / 0.05);
#else                        // kernels before 1/T and 1/eps were rows
    Cp[PS_T * TILE + j] = T(0.01);
    for (int o = 0; o < 3; o++) Cp[(PS_EPS + o) * TILE + j] = T(0.05);
#endif
    // the car: ks kn kt c1 c2 c3 h a b 1/m 1/Iy 1/Ix 1/mu, then the tyres' static loads, then (kernels with
    // them: NC = 19) no anti-roll bars
    const double car[19] = {2e4, 1e6, 2e5, 1.5e3, 2e2, 1e2, 0.75, 1.2, 1.4, 1 / 1500.0, 1 / 2500.0, 1 / 500.0,
                            1 / 40.0, 4e3, 4e3, 4e3, 4e3, 0.0, 0.0};
    for (int r = 0; r < NC; r++) P[r * TILE + j] = T(car[r]);
  }
  for (auto& v : S) v = T(0.01) * u();
  for (auto& v : X) v = T(0.01) * u();
  for (auto& v : Z) v = u();
#ifdef JAXSUSP_NORM_BOUND    // the weights' norm bounds unknown, as a tile's loading leaves them
  for (int j = 0; j < 3 * TILE; j++) Z[SC_WB * TILE + j] = std::numeric_limits<T>::infinity();
#endif
  for (auto& v : qa) v = T(0.005) * u();
  for (auto& v : qb) v = T(0.005) * u();
  const T dt = T(1e-3);
  auto t0 = std::chrono::steady_clock::now();
  for (long i = 0; i < calls; i++) {
    if (which == 0)
      tile_sample<T, true, false>(P.data(), X.data(), U.data(), a3.data(), d4.data(), v4.data(), zt4.data(),
                                  fin.data(), qa.data(), qb.data(), T(3e-5), dt, dt / 2, dt / 6);
    else if (which == 1)
      psmc_fuzzy5<T, false JAXSUSP_UNI_ARG>(Cp.data(), S.data(), nullptr, Z.data(), nullptr, dt);
    else
      psmc_update<T, true, true JAXSUSP_UNI_ARG>(Cp.data(), S.data(), nullptr, X.data(), U.data(), Z.data(), nullptr, n, dt, T(3e-5));
    for (int j = 0; j < TILE; j++) X[j] = T(0.999) * X[j] + T(1e-9) * U[j];   // keep the inputs moving, bounded
  }
  const double sec = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  volatile T sink = X[0] + S[PSS_W * TILE] + U[1];
  (void)sink;
  return sec / calls * 1e9 / TILE;
}

int main(int argc, char** argv) {
  const long calls = std::atol(argv[1]);
  const int which = std::atoi(argv[2]), f64 = std::atoi(argv[3]);
  std::printf("%.3f\n", f64 ? per_car_ns<double>(calls, which) : per_car_ns<float>(calls, which));
}
"""

PARTS = ("rk4 step (tile_sample)", "psmc_fuzzy5", "psmc_update")


def build(src_dir, out, uniform=False):
    """The harness against the kernel source in ``src_dir``, as jaxsusp.native builds the kernel (its
    flags, XLA's FFI headers), but as a program; with ``uniform`` the controller functions' variant for
    tiles whose lanes share their constants (kernels before it have only the per-lane one)."""
    import jax
    from jaxsusp import native
    with open(os.path.join(src_dir, "harness.cc"), "w") as f:
        f.write(HARNESS)
    flags = [x for x in native.FLAGS if x not in ("-shared", "-fPIC")]
    with open(os.path.join(src_dir, "rollout.cc")) as f:
        text = f.read()
    if "PS_IT =" in text:
        flags.append("-DJAXSUSP_RECIPROCALS")
    if "SC_WB" in text:
        flags.append("-DJAXSUSP_NORM_BOUND")
    uni_arg = (",true" if uniform else ",false") if "JAXSUSP_CJ" in text else ""
    flags.append(f"-DJAXSUSP_UNI_ARG={uni_arg}")
    cmd = [shutil.which(os.environ.get("CXX", "g++")), *flags, "-w", "-I", jax.ffi.include_dir(), "-I", src_dir, "-o", out,
           os.path.join(src_dir, "harness.cc")]
    subprocess.run(cmd, check=True)


def sources(rev, dest):
    os.makedirs(dest, exist_ok=True)
    for name in ("rollout.cc", "adjoint.h"):
        path = f"jaxsusp/_native/{name}"
        if rev is None:
            shutil.copy(os.path.join(ROOT, path), os.path.join(dest, name))
        else:
            text = subprocess.run(["git", "-C", ROOT, "show", f"{rev}:{path}"], check=True, capture_output=True).stdout
            with open(os.path.join(dest, name), "wb") as f:
                f.write(text)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python3 -m benchmarks psmc-parts", description=__doc__.split("\n\n")[0])
    ap.add_argument("--against", default=None, help="a git revision whose kernel is timed alternately too")
    ap.add_argument("--precisions", nargs="+", default=["float64", "float32"], choices=["float64", "float32"])
    ap.add_argument("--calls", type=int, default=None, help="calls per timing (default 50000; quick 2000)")
    ap.add_argument("--rounds", type=int, default=None, help="alternations, min reported (default 3; quick 1)")
    ap.add_argument("--uniform", action="store_true",
                    help="time the controller functions' variant for tiles whose lanes share their constants "
                         "(what a batch with one controller runs), where the kernel has it")
    harness.add_common(ap)
    a = ap.parse_args(argv)
    kind = harness.fill_defaults(a, dict(calls=50000, rounds=3), dict(calls=2000, rounds=1),
                                 extra_custom=a.against is not None or a.uniform
                                 or a.precisions != ["float64", "float32"])
    run = harness.Run("psmc-parts", argv, kind, dict(against=a.against, precisions=a.precisions, calls=a.calls,
                                                      rounds=a.rounds, uniform=a.uniform, tile="one tile"))
    with tempfile.TemporaryDirectory() as tmp:
        kernels = {"tree": None} if a.against is None else {"tree": None, a.against: a.against}
        exe = {}
        for label, rev in kernels.items():
            d = os.path.join(tmp, label.replace("/", "_").replace("~", "_"))
            sources(rev, d)
            exe[label] = os.path.join(d, "harness")
            build(d, exe[label], a.uniform)
        for prec in a.precisions:
            best = {(k, w): float("inf") for k in exe for w in range(3)}
            for _ in range(a.rounds):
                for w in range(3):
                    for k, path in exe.items():
                        out = subprocess.run([path, str(a.calls), str(w), str(int(prec == "float64"))],
                                             check=True, capture_output=True, text=True).stdout
                        best[(k, w)] = min(best[(k, w)], float(out))
            print(f"{prec}: ns per car (min of {a.rounds} alternated timings of {a.calls} calls on one tile)")
            for k in exe:
                rk4, fz, up = (best[(k, w)] for w in range(3))
                law = up - fz
                print(f"  {k:>10}: rk4 step {rk4:7.2f} | psmc_fuzzy5 {fz:7.2f} ({fz / rk4:.2f}x rk4) | "
                      f"psmc_update {up:7.2f} ({up / rk4:.2f}x), of which the law without the fuzzy system "
                      f"{law:6.2f} ({law / rk4:.2f}x)")
                peer = f"rk4 step (tile_sample) {prec}" + ("" if k == "tree" else f", {k}")
                for part, v in (("psmc_fuzzy5", fz), ("psmc_update", up), ("psmc_update without psmc_fuzzy5", law)):
                    run.figure(f"{part} {prec}" + ("" if k == "tree" else f", {k}"), v, "ns/car", peer, rk4,
                               summary=k == "tree" and part != "psmc_update without psmc_fuzzy5", precision=prec,
                               kernel=k)
            if a.against is not None:
                for w, part in enumerate(PARTS):
                    run.figure(f"{part} {prec}, working tree", best[("tree", w)], "ns/car", f"{part} {prec}, "
                               f"{a.against}", best[(a.against, w)], summary=True, precision=prec)
    return run.finish(a.results_dir)
