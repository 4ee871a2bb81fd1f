// The passive full car's RK4 rollout with the streaming metrics, fused into one XLA FFI kernel (CPU).
//
// The same equations and statistics as the library's XLA engine, to rounding (jaxsusp.simulate.rollout with
// jaxsusp.streaming.streaming_summary's update, for the passive controller, the ideal actuator and the
// two-sided tyre): classical RK4 with the road linear inside the step, the nonlinear spring
// ks d + kn d^3 and the damper c1 v + c2 |v| + c3 v / sqrt(|v| + eps) of eqs 2-4, and, at every sample,
// the running sums of squares and peaks, the tyre lift count, the travel excess, the divergence flag
// and any number of biquad cascades (ISO 2631-1 weightings, band filters; Direct Form II transposed).
// jaxsusp/native.py builds it on first use and checks it against the XLA engine in the tests.
//
// Why a native kernel: XLA:CPU runs the step as a chain of small kernels over the batch, each
// streaming its operands through memory; here a tile of TILE cars sits in the SIMD lanes of one loop
// and a car's 14 states stay in registers through the four stages (benchmarks/RESULTS.md: 4x numba
// float32 against XLA's 0.7x). Every car, the last partial tile's included, runs through the same
// vector code (padded lanes repeat a real car and are not written back), and every worker thread runs
// in the calling thread's floating-point mode (XLA flushes denormals), so a car's result does not
// depend on where it sits in the batch or on the thread count: such runs agree bit for bit.
//
// Layout: batch last. q (L + 1, 4, B) the road at steps start .. start + L; x (14, B); car (17, B):
// ks kn kt c1 c2 c3 h a b 1/m 1/Jy 1/Jx 1/mu and the four static wheel loads; acc (NA, B) the
// accumulator rows (see native.py: ACC_ROWS); filt (NSEC, 2, B) the cascades' registers; bad (B) the
// first diverged step or -1. sos (NSEC, 5): b0 b1 b2 a1 a2 per section (a0 = 1); chains (NCH, 4) int32:
// signal (0 heave, 1 pitch, 2 roll acceleration), first section, end section, accumulator row of y^2.
// The chain `quartic_chain` (or none, -1) also adds y^4 to row `quartic_row` (the VDV).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <thread>
#if defined(__x86_64__) || defined(__i386__)
#include <xmmintrin.h>
#define JAXSUSP_GET_FPMODE() _mm_getcsr()
#define JAXSUSP_SET_FPMODE(m) _mm_setcsr(m)
#else
#define JAXSUSP_GET_FPMODE() 0u
#define JAXSUSP_SET_FPMODE(m) ((void)(m))
#endif
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int TILE = 64;
constexpr int NX = 14, NC = 17;
// accumulator rows (keep in step with native.py)
constexpr int SQ = 0, PK = 3, D_SQ = 6, D_PK = 10, ZT_SQ = 14, ZT_PK = 18, LIFT = 22, TRAVEL = 26, N_FIXED = 30;

// dx/dt of the passive car (u = 0) at state X with road QQ into K, the suspension deflections into D.
// A macro, not a function: GCC vectorises the lane loop only while these small arrays are never
// passed by address (then they become registers); a function, even inlined, keeps them in memory.
#define JAXSUSP_DERIV(X, QQ, K, D)                                                                        \
  do {                                                                                                   \
    const T zf = X[0] - a * X[1], zr = X[0] + b * X[1], hp = h * X[2];                                   \
    const T vf = X[7] - a * X[8], vr = X[7] + b * X[8], hv = h * X[9];                                   \
    D[0] = zf + hp - X[3]; D[1] = zf - hp - X[4]; D[2] = zr + hp - X[5]; D[3] = zr - hp - X[6];          \
    const T v_[4] = {vf + hv - X[10], vf - hv - X[11], vr + hv - X[12], vr - hv - X[13]};                \
    T F_[4];                                                                                             \
    _Pragma("GCC unroll 4") for (int i_ = 0; i_ < 4; i_++) {                                             \
      const T di = D[i_], vi = v_[i_], av = std::fabs(vi);                                               \
      F_[i_] = ks * di + kn * (di * di * di) + c1 * vi + c2 * av + c3 * (vi / std::sqrt(av + E));        \
    }                                                                                                    \
    _Pragma("GCC unroll 7") for (int i_ = 0; i_ < 7; i_++) K[i_] = X[7 + i_];                            \
    K[7] = -(F_[0] + F_[1] + F_[2] + F_[3]) * im;                                                        \
    K[8] = (a * (F_[0] + F_[1]) - b * (F_[2] + F_[3])) * ijy;                                            \
    K[9] = h * (-F_[0] + F_[1] - F_[2] + F_[3]) * ijx;                                                   \
    _Pragma("GCC unroll 4") for (int i_ = 0; i_ < 4; i_++) K[10 + i_] = (F_[i_] - kt * (X[3 + i_] - QQ[i_])) * imu; \
  } while (0)

template <typename T>
struct Chains {
  const T* sos;
  const int32_t* ch;
  int nch;
  int quartic_chain, quartic_row;
};

// The biquad cascades of one sample over the tile: body accelerations acc3 (3, TILE) in, y^2 (and the
// quartic chain's y^4) into the accumulator rows. The lanes are the innermost loop, so it vectorises.
template <typename T>
static inline void filter(T* acc, T* filt, const T* acc3, bool on, const Chains<T>& f) {
  const T w = on ? T(1) : T(0);
  alignas(64) T y[TILE];
  for (int c = 0; c < f.nch; c++) {
    const T* in = acc3 + f.ch[4 * c] * TILE;
    for (int j = 0; j < TILE; j++) y[j] = in[j];
    for (int s = f.ch[4 * c + 1]; s < f.ch[4 * c + 2]; s++) {
      const T b0 = f.sos[5 * s], b1 = f.sos[5 * s + 1], b2 = f.sos[5 * s + 2], a1 = f.sos[5 * s + 3],
              a2 = f.sos[5 * s + 4];
      T* r0 = filt + (2 * s) * TILE;
      T* r1 = r0 + TILE;
#pragma omp simd
      for (int j = 0; j < TILE; j++) {
        const T xin = y[j], out = b0 * xin + r0[j];
        r0[j] = b1 * xin - a1 * out + r1[j];
        r1[j] = b2 * xin - a2 * out;
        y[j] = out;
      }
    }
    T* sq = acc + f.ch[4 * c + 3] * TILE;
#pragma omp simd
    for (int j = 0; j < TILE; j++) sq[j] += w * y[j] * y[j];
    if (c == f.quartic_chain) {
      T* q4 = acc + f.quartic_row * TILE;
#pragma omp simd
      for (int j = 0; j < TILE; j++) q4[j] += w * (y[j] * y[j]) * (y[j] * y[j]);
    }
  }
}

// max by value (std::max returns a reference, which GCC keeps as a branch inside the lane loop). Unlike
// jnp.maximum it drops a NaN; where that could matter the state is non-finite too, the car is flagged
// diverged and finalize makes every metric NaN.
template <typename T>
static inline T maxv(T p, T q) { return p > q ? p : q; }

// One sample of a tile: the derivative there (its accelerations, deflections, tyre deflections and
// finiteness go to the statistics), then, if `advance`, the RK4 step to the next sample. The lanes are
// the loop; its body is straight-line code on the lane's registers.
template <typename T, bool advance>
static inline void tile_sample(const T* __restrict P, T* __restrict X, T* __restrict a3, T* __restrict d4,
                               T* __restrict zt4, int32_t* __restrict fin, const T* __restrict qa,
                               const T* __restrict qb, T E, T dt, T h2, T h6) {
  const T half = T(0.5), two = T(2), big = std::numeric_limits<T>::max();
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    const T ks = P[0 * TILE + j], kn = P[1 * TILE + j], kt = P[2 * TILE + j], c1 = P[3 * TILE + j],
            c2 = P[4 * TILE + j], c3 = P[5 * TILE + j], h = P[6 * TILE + j], a = P[7 * TILE + j],
            b = P[8 * TILE + j], im = P[9 * TILE + j], ijy = P[10 * TILE + j], ijx = P[11 * TILE + j],
            imu = P[12 * TILE + j];
    T x[NX], y[NX], k1[NX], k2[NX], k3[NX], k4[NX], d[4];
    T q0[4], qm[4], q1[4];
#pragma GCC unroll 16
    for (int i = 0; i < NX; i++) x[i] = X[i * TILE + j];
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) q0[i] = qa[i * TILE + j];
    JAXSUSP_DERIV(x, q0, k1, d);
    // what the statistics need (tile_stats, a loop of its own: fused into this one it made the whole
    // step 40% slower)
    int finite = 1;   // an int mask, not a bool: it vectorises
#pragma GCC unroll 16
    for (int i = 0; i < NX; i++) finite &= int(std::fabs(x[i]) <= big);
    fin[j] = finite;
#pragma GCC unroll 3
    for (int i = 0; i < 3; i++) a3[i * TILE + j] = k1[7 + i];
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) { d4[i * TILE + j] = d[i]; zt4[i * TILE + j] = x[3 + i] - q0[i]; }
    if (advance) {
#pragma GCC unroll 4
      for (int i = 0; i < 4; i++) { q1[i] = qb[i * TILE + j]; qm[i] = half * (q0[i] + q1[i]); }
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) y[i] = x[i] + h2 * k1[i];
      JAXSUSP_DERIV(y, qm, k2, d);
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) y[i] = x[i] + h2 * k2[i];
      JAXSUSP_DERIV(y, qm, k3, d);
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) y[i] = x[i] + dt * k3[i];
      JAXSUSP_DERIV(y, q1, k4, d);
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) X[i * TILE + j] = x[i] + h6 * (k1[i] + two * k2[i] + two * k3[i] + k4[i]);
    }
  }
}

// The statistics of one sample of a tile (streaming_summary's update for u = 0): sums of squares and
// peaks, the tyre lift count, the travel excess (if a limit is set) and the first diverged step.
template <typename T, bool travel>
static inline void tile_stats(const T* __restrict P, T* __restrict A, int32_t* __restrict bad,
                              const T* __restrict a3, const T* __restrict d4, const T* __restrict zt4,
                              const int32_t* __restrict fin, int64_t step, bool on, T tl, T dd) {
  const T w = on ? T(1) : T(0);
  const int32_t k_now = static_cast<int32_t>(step);
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    int ok = fin[j];
    const T kt = P[2 * TILE + j];
#pragma GCC unroll 3
    for (int i = 0; i < 3; i++) {
      const T acc = a3[i * TILE + j];
      A[(SQ + i) * TILE + j] += w * acc * acc;
      A[(PK + i) * TILE + j] = maxv(A[(PK + i) * TILE + j], w * std::fabs(acc));
    }
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) {
      const T di = d4[i * TILE + j], zt = zt4[i * TILE + j], Si = P[(13 + i) * TILE + j];
      A[(D_SQ + i) * TILE + j] += w * di * di;
      A[(D_PK + i) * TILE + j] = maxv(A[(D_PK + i) * TILE + j], w * std::fabs(di));
      A[(ZT_SQ + i) * TILE + j] += w * zt * zt;
      A[(ZT_PK + i) * TILE + j] = maxv(A[(ZT_PK + i) * TILE + j], w * std::fabs(zt));
      A[(LIFT + i) * TILE + j] += (kt * zt > Si) ? w : T(0);
      if (travel) {
        const T ex = maxv(std::fabs(di) - tl, T(0));
        A[(TRAVEL + i) * TILE + j] += w * ex * ex;
      }
      ok &= int(std::fabs(di) < dd);
    }
    const int32_t bj = bad[j];
    bad[j] = bj < 0 ? (ok ? bj : k_now) : bj;
  }
}

template <ffi::DataType DT>
ffi::Error PassiveRollout(ffi::Buffer<DT> q, ffi::Buffer<DT> x_in, ffi::Buffer<DT> car, ffi::Buffer<DT> acc_in,
                          ffi::Buffer<DT> filt_in, ffi::Buffer<ffi::S32> bad_in, ffi::Buffer<DT> sos,
                          ffi::Buffer<ffi::S32> chains, ffi::Buffer<ffi::S32> start_buf, double dt, double eps,
                          int64_t k0, double travel_limit, double div_defl, int64_t with_last,
                          int64_t quartic_chain, int64_t quartic_row, int64_t batch_first, int64_t threads,
                          ffi::ResultBuffer<DT> x_out, ffi::ResultBuffer<DT> acc_out, ffi::ResultBuffer<DT> filt_out,
                          ffi::ResultBuffer<ffi::S32> bad_out) {
  using T = ffi::NativeType<DT>;
  const auto qd = q.dimensions();
  // q (L + 1, 4, B) batch last, or (B, L + 1, 4) batch first (a caller's own layout: no transpose)
  if (qd.size() != 3 || qd[batch_first ? 2 : 1] != 4)
    return ffi::Error::InvalidArgument("q must have shape (L + 1, 4, B), or (B, L + 1, 4) with batch_first");
  // the road's batch axis is B or 1 (one road under every car: read with a zero stride, not copied)
  const int64_t L = (batch_first ? qd[1] : qd[0]) - 1, Bq = batch_first ? qd[0] : qd[2];
  const int64_t B = x_in.dimensions().size() == 2 ? x_in.dimensions()[1] : 0;
  if (Bq != B && Bq != 1) return ffi::Error::InvalidArgument("q's batch axis must be B or 1");
  const int64_t sT = batch_first ? 4 : 4 * Bq, sI = batch_first ? 1 : Bq;
  const int64_t sB = Bq == 1 ? 0 : (batch_first ? 4 * (L + 1) : 1);
  const int64_t NA = acc_in.dimensions()[0], NSEC = filt_in.dimensions()[0];
  const int nch = static_cast<int>(chains.dimensions()[0]);
  const int64_t NSOS = sos.dimensions()[0];
  if (x_in.dimensions()[0] != NX || car.dimensions()[0] != NC || car.dimensions()[1] != B ||
      acc_in.dimensions()[1] != B || NA < N_FIXED || L < 0 || filt_in.dimensions().size() != 3 ||
      filt_in.dimensions()[1] != 2 || filt_in.dimensions()[2] != B || bad_in.dimensions()[0] != B ||
      NSOS != NSEC || (quartic_chain >= 0 && (quartic_row < N_FIXED || quartic_row >= NA)))
    return ffi::Error::InvalidArgument("inconsistent shapes of q, x, car, acc, filt, bad or sos");
  for (int c = 0; c < static_cast<int>(chains.dimensions()[0]); c++) {
    const int32_t* ch = chains.typed_data() + 4 * c;
    if (ch[0] < 0 || ch[0] > 2 || ch[1] < 0 || ch[2] < ch[1] || ch[2] > NSEC || ch[3] < N_FIXED || ch[3] >= NA)
      return ffi::Error::InvalidArgument("a filter chain refers to a section or row that does not exist");
  }
  const int64_t start = start_buf.typed_data()[0];
  const T* Q = q.typed_data();
  const T* C = car.typed_data();
  const Chains<T> f{sos.typed_data(), chains.typed_data(), nch, static_cast<int>(quartic_chain),
                    static_cast<int>(quartic_row)};
  const T h = T(dt), h2 = T(0.5 * dt), h6 = T(dt / 6.0), E = T(eps);
  const T tl = T(travel_limit), dd = T(div_defl);
  const int64_t n_tiles = (B + TILE - 1) / TILE;

  // Tiles are independent: worker w takes tiles w, w + W, ...; each car's arithmetic is the same
  // whatever the number of workers.
  const unsigned fpmode = JAXSUSP_GET_FPMODE();       // XLA's thread: denormals flushed
  auto work = [&](int64_t first, int64_t stride) {
    JAXSUSP_SET_FPMODE(fpmode);
    std::vector<T> X(NX * TILE), A(NA * TILE), Fl(std::max<int64_t>(NSEC, 1) * 2 * TILE), P(NC * TILE);
    std::vector<T> qa(4 * TILE), qb(4 * TILE), a3(3 * TILE), d4(4 * TILE), zt4(4 * TILE);
    std::vector<int32_t> bad(TILE), fin(TILE);
    for (int64_t tile = first; tile < n_tiles; tile += stride) {
      const int64_t lo = tile * TILE;
      const int n = static_cast<int>(std::min<int64_t>(TILE, B - lo));
      int64_t lane[TILE];                                  // padded lanes repeat the last car
      for (int j = 0; j < TILE; j++) lane[j] = lo + std::min(j, n - 1);
      for (int j = 0; j < TILE; j++) {
        const int64_t b = lane[j];
        for (int i = 0; i < NX; i++) X[i * TILE + j] = x_in.typed_data()[i * B + b];
        for (int i = 0; i < NC; i++) P[i * TILE + j] = C[i * B + b];
        for (int64_t r = 0; r < NA; r++) A[r * TILE + j] = acc_in.typed_data()[r * B + b];
        for (int64_t s = 0; s < 2 * NSEC; s++) Fl[s * TILE + j] = filt_in.typed_data()[s * B + b];
        bad[j] = bad_in.typed_data()[b];
        for (int i = 0; i < 4; i++) qa[i * TILE + j] = Q[b * sB + i * sI];
      }
      T* Xp = X.data(); T* Ap = A.data(); T* Fp = Fl.data(); T* Pp = P.data(); int32_t* badp = bad.data();
      T* qap = qa.data(); T* qbp = qb.data(); T* a3p = a3.data();
      T* d4p = d4.data(); T* zt4p = zt4.data(); int32_t* finp = fin.data();
      for (int64_t s = 0; s <= L; s++) {
        const bool last = (s == L);
        if (last && !with_last) break;
        const int64_t step = start + s;
        const bool on = step >= k0;
        if (!last) {
          const T* qn = Q + (s + 1) * sT;
          for (int j = 0; j < TILE; j++)
            for (int i = 0; i < 4; i++) qbp[i * TILE + j] = qn[lane[j] * sB + i * sI];
        }
        if (last)
          tile_sample<T, false>(Pp, Xp, a3p, d4p, zt4p, finp, qap, qbp, E, h, h2, h6);
        else
          tile_sample<T, true>(Pp, Xp, a3p, d4p, zt4p, finp, qap, qbp, E, h, h2, h6);
        if (travel_limit > 0)
          tile_stats<T, true>(Pp, Ap, badp, a3p, d4p, zt4p, finp, step, on, tl, dd);
        else
          tile_stats<T, false>(Pp, Ap, badp, a3p, d4p, zt4p, finp, step, on, tl, dd);
        filter(Ap, Fp, a3p, on, f);
        std::swap(qap, qbp);
      }
      for (int j = 0; j < n; j++) {
        const int64_t b = lo + j;
        for (int i = 0; i < NX; i++) x_out->typed_data()[i * B + b] = Xp[i * TILE + j];
        for (int64_t r = 0; r < NA; r++) acc_out->typed_data()[r * B + b] = Ap[r * TILE + j];
        for (int64_t s = 0; s < 2 * NSEC; s++) filt_out->typed_data()[s * B + b] = Fp[s * TILE + j];
        bad_out->typed_data()[b] = badp[j];
      }
    }
  };
  const int64_t W = std::max<int64_t>(1, std::min<int64_t>(threads, n_tiles));
  std::vector<std::thread> pool;
  for (int64_t w = 1; w < W; w++) pool.emplace_back(work, w, W);
  work(0, W);
  for (auto& t : pool) t.join();
  return ffi::Error::Success();
}

}  // namespace

#define JAXSUSP_BIND(DT)                                                                                  \
  ffi::Ffi::Bind()                                                                                       \
      .Arg<ffi::Buffer<DT>>()        /* q */                                                             \
      .Arg<ffi::Buffer<DT>>()        /* x */                                                             \
      .Arg<ffi::Buffer<DT>>()        /* car */                                                           \
      .Arg<ffi::Buffer<DT>>()        /* acc */                                                           \
      .Arg<ffi::Buffer<DT>>()        /* filt */                                                          \
      .Arg<ffi::Buffer<ffi::S32>>()  /* bad */                                                           \
      .Arg<ffi::Buffer<DT>>()        /* sos */                                                           \
      .Arg<ffi::Buffer<ffi::S32>>()  /* chains */                                                        \
      .Arg<ffi::Buffer<ffi::S32>>()  /* start */                                                         \
      .Attr<double>("dt")                                                                                \
      .Attr<double>("eps")                                                                               \
      .Attr<int64_t>("k0")                                                                               \
      .Attr<double>("travel_limit")                                                                      \
      .Attr<double>("div_defl")                                                                          \
      .Attr<int64_t>("with_last")                                                                        \
      .Attr<int64_t>("quartic_chain")                                                                    \
      .Attr<int64_t>("quartic_row")                                                                      \
      .Attr<int64_t>("batch_first")                                                                      \
      .Attr<int64_t>("threads")                                                                          \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<ffi::S32>>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsuspPassiveF32, PassiveRollout<ffi::F32>, JAXSUSP_BIND(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsuspPassiveF64, PassiveRollout<ffi::F64>, JAXSUSP_BIND(ffi::F64));
