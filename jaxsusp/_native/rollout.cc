// The full car's RK4 rollout under the passive, Skyhook, LQR or PSMC controller, with the streaming
// metrics, fused into one XLA FFI kernel (CPU).
//
// The same equations and statistics as the library's XLA engine, to rounding (jaxsusp.simulate.rollout with
// jaxsusp.streaming.streaming_summary's update, for the ideal actuator and the two-sided tyre): classical RK4
// with the road linear inside the step and the force held over the control period, the nonlinear spring
// ks d + kn d^3 and the damper c1 v + c2 |v| + c3 v / sqrt(|v| + eps) of eqs 2-4, the anti-roll bars'
// forces k / l^2 (d_left - d_right) (jaxsusp.model.anti_roll_force); the controllers' laws of
// jaxsusp/controllers (skyhook.py, lqr.py, psmc.py with fuzzy.py); and, at every sample, the running sums of
// squares and peaks, the tyre lift count, the travel excess, the actuator force statistics, the divergence
// flag and any number of biquad cascades (ISO 2631-1 weightings, band filters; Direct Form II transposed).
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
// Layout: batch last. q (L + 1, 4, B) the road at steps start .. start + L; x (14, B); car (19, B):
// ks kn kt c1 c2 c3 h a b 1/m 1/Jy 1/Jx 1/mu, the four static wheel loads, then the front and rear
// anti-roll bars' k_af / l^2 and k_ar / l^2 (rows CAR_ARB, CAR_ARB + 1); acc (NA, B) the
// accumulator rows (see native.py: ROWS); filt (NSEC, 2, B) the cascades' registers; bad (B) the
// first diverged step or -1; ctl (NCP, B) the controller's constants and cst (NS, B) its state
// (layouts below and in native.py). sos (NSEC, 5): b0 b1 b2 a1 a2 per section (a0 = 1); chains (NCH, 4)
// int32: signal (0 heave, 1 pitch, 2 roll acceleration), first section, end section, accumulator row of
// y^2. The chain `quartic_chain` (or none, -1) also adds y^4 to row `quartic_row` (the VDV).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <new>
#include <thread>
#include <type_traits>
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

// A tile's rows in memory aligned to a cache line (64 bytes): std::vector's storage comes from malloc,
// 16-byte aligned, so that half the time every fourth 32-byte load of a row crossed a cache line; timed
// alone on one tile (bench_psmc_parts.py), PSMC's fuzzy system was 7-9 % slower (float64) with its rows
// 16 bytes off a line than on one.
template <typename T>
struct LineAllocator {
  using value_type = T;
  static constexpr std::size_t kLine = 64;
  LineAllocator() = default;
  template <typename U>
  LineAllocator(const LineAllocator<U>&) {}
  T* allocate(std::size_t n) {
    void* p = ::operator new(n * sizeof(T), std::align_val_t(kLine));
    return static_cast<T*>(p);
  }
  void deallocate(T* p, std::size_t) { ::operator delete(p, std::align_val_t(kLine)); }
  template <typename U>
  bool operator==(const LineAllocator<U>&) const { return true; }
  template <typename U>
  bool operator!=(const LineAllocator<U>&) const { return false; }
};
template <typename T>
using Rows = std::vector<T, LineAllocator<T>>;
constexpr int NX = 14, NC = 19;
// the car's rows of the anti-roll bars' stiffness k / l^2 [N/m], front then rear (after the static loads)
constexpr int CAR_ARB = 17;
// accumulator rows (keep in step with native.py)
constexpr int SQ = 0, PK = 3, D_SQ = 6, D_PK = 10, ZT_SQ = 14, ZT_PK = 18, LIFT = 22, TRAVEL = 26, U_SQ = 30,
              U_PK = 31, PWR = 32, DU_SQ = 33, U_PREV = 34, FORCE_EX = 38, N_FIXED = 39;
// controllers (keep in step with native.py: KINDS)
constexpr int PASSIVE = 0, SKYHOOK = 1, LQR = 2, PSMC = 3;
// Skyhook's constants: P (4, 3) of its model, c_sky, c1, u_max
constexpr int SK_P = 0, SK_CSKY = 12, SK_C1 = 13, SK_UMAX = 14, SK_N = 15;
// LQR's: the gain (4, 18) on [x, q], u_max
constexpr int LQ_K = 0, LQ_UMAX = 72, LQ_N = 73;
// PSMC's: K (4, 3), (P'P)^-1 P' (3, 4), the model's P (4, 3) and G (3, 4), k1, k0, eta, 1 / eps (3 each),
// 1 / T, lambda_mu, M0, omega_ref, zeta_ref, c_g, u_max, the model's ks kn c1 c2 c3 and its anti-roll bars'
// k_af / l^2, k_ar / l^2, then the centres and the reciprocal widths (3, 2, n_mf) each. Its state: int(e),
// y_r, dy_r (3 each), then the weights (3, n_mf^2).
constexpr int PS_K = 0, PS_PINV = 12, PS_PM = 24, PS_GM = 36, PS_K1 = 48, PS_K0 = 51, PS_ETA = 54, PS_IEPS = 57,
              PS_IT = 60, PS_RATE = 61, PS_M0 = 62, PS_OM = 63, PS_ZETA = 64, PS_GH = 65, PS_UMAX = 66,
              PS_KS = 67, PS_KN = 68, PS_C1 = 69, PS_C2 = 70, PS_C3 = 71, PS_ARBF = 72, PS_ARBR = 73,
              PS_CEN = 74;
constexpr int PSS_INT = 0, PSS_YR = 3, PSS_DYR = 6, PSS_W = 9;
constexpr int MAX_MF = 9;

// dx/dt of the car at state X with road QQ and actuator forces UU (ACTIVE) into K, the suspension
// deflections into D and their rates into V; the anti-roll bars' k / l^2 are kaf and kar (their forces
// added to the suspension forces after the actuators', as jaxsusp.model.state_derivative adds them). A
// macro, not a function: GCC vectorises the lane loop only while these small arrays are never passed by
// address (then they become registers); a function, even inlined, keeps them in memory.
#define JAXSUSP_DERIV(X, QQ, UU, K, D, V)                                                                 \
  do {                                                                                                   \
    const T zf = X[0] - a * X[1], zr = X[0] + b * X[1], hp = h * X[2];                                   \
    const T vf = X[7] - a * X[8], vr = X[7] + b * X[8], hv = h * X[9];                                   \
    D[0] = zf + hp - X[3]; D[1] = zf - hp - X[4]; D[2] = zr + hp - X[5]; D[3] = zr - hp - X[6];          \
    V[0] = vf + hv - X[10]; V[1] = vf - hv - X[11]; V[2] = vr + hv - X[12]; V[3] = vr - hv - X[13];      \
    T F_[4];                                                                                             \
    _Pragma("GCC unroll 4") for (int i_ = 0; i_ < 4; i_++) {                                             \
      const T di = D[i_], vi = V[i_], av = std::fabs(vi);                                                \
      F_[i_] = ks * di + kn * (di * di * di) + c1 * vi + c2 * av + c3 * (vi / std::sqrt(av + E));        \
      if (active) F_[i_] = F_[i_] - UU[i_];                                                              \
    }                                                                                                    \
    {                                                                                                    \
      const T fa_ = kaf * (D[0] - D[1]), ra_ = kar * (D[2] - D[3]);                                      \
      F_[0] = F_[0] + fa_; F_[1] = F_[1] - fa_; F_[2] = F_[2] + ra_; F_[3] = F_[3] - ra_;                \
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
static inline void filter(T* acc, T* filt, const T* acc3, bool on, const Chains<T>& f, T* yout = nullptr) {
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
    if (yout)                          // the chain's output, for the adjoint's record
      for (int j = 0; j < TILE; j++) yout[c * TILE + j] = y[j];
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

// max by value (std::max returns a reference, which GCC keeps as a branch inside the lane loop).
// Unlike jnp.maximum they may drop a NaN: they serve the running peaks, where the state is then
// non-finite too, the car is flagged diverged and finalize makes every metric NaN.
template <typename T>
static inline T maxv(T p, T q) { return p > q ? p : q; }
template <typename T>
static inline T minv(T p, T q) { return p < q ? p : q; }
// jnp.clip(u, -m, m), a NaN kept (as jnp.clip keeps it: the state turns NaN and the car is flagged)
template <typename T>
static inline T clipv(T u, T m) { return u > m ? m : (u < -m ? -m : u); }

// f(std::bool_constant<a>{}[, std::bool_constant<b>{}]): run-time flags made template arguments, for the
// functions whose lane loops they select in (a flag inside a lane loop can keep GCC from vectorising it).
template <typename F>
static inline void with_flag(bool a, F&& f) {
  if (a) f(std::true_type{});
  else f(std::false_type{});
}
template <typename F>
static inline void with_flags(bool a, bool b, F&& f) {
  if (a) {
    if (b) f(std::true_type{}, std::true_type{});
    else f(std::true_type{}, std::false_type{});
  } else {
    if (b) f(std::false_type{}, std::true_type{});
    else f(std::false_type{}, std::false_type{});
  }
}

// exp(d / 2) for d <= 0 in vector code (libm's exp is a call GCC does not vectorise without fast-math);
// the fuzzy memberships exp(-z^2 / 2), normalised by their largest, take it as exp_half(min z^2 - z^2)
// (30 per car and control step). Cody-Waite reduction d / 2 = n ln2 + r, |r| <= ln2 / 2, a polynomial
// for exp(r), and 2^n built in the exponent bits. The polynomial is the Taylor one of degree 13
// (float64) or 7 (float32) economised by Chebyshev polynomials to degree 11 or 6 on |r| <= 0.3467
// (exact rational arithmetic, then rounded): its own relative error is 1.2e-17 (float64) or 1.5e-8
// (float32), 0.11 or 0.24 of half an ulp. The function's error, measured against long double exp over
// 2e7 arguments d / 2 in [-700, 0]: 0.94 ulp (float64) and 1.02 ulp (float32), where the Taylor
// polynomials gave 0.88 and 0.92, for two (float64) or one (float32) multiply-add fewer. The factor 1/2
// is in the constants (1/2 log2(e), 2 ln2's two parts, the coefficients scaled by 2^-k for the
// polynomial in 2 r): scaling by a power of two commutes with every rounding, so this gives the bits of
// the same function of d / 2 without the multiplication. The float64 polynomial's terms from r^4 on are
// summed in Estrin's scheme (pairs, then pairs of pairs), the last four in Horner's: the chain of
// dependent multiply-adds is 7 long instead of 11, so more of the 30 exponentials are in flight, for two
// multiplications more. Measured: PSMC's fuzzy system 4-5 % faster (float64, bench_psmc_parts.py's
// harness, the two versions alternated in one process); the error the same as Horner's in the same
// test, 0.917 ulp at most over 8.4e6 arguments (of which a third in [-14, 0] and a third in [-0.7, 0]).
// Regrouping the last terms too was no faster (1 % slower than Horner's alone in one run) and 0.95
// ulp. The argument is clamped where 2^n would leave the normal range (exp(-708) ~ 3e-308, exp(-87) ~
// 2e-38): XLA's exp with flushed denormals gives 0 or a denormal there, which no result of the fuzzy
// system can tell apart (memberships are divided by their sum, which is at least 1). The float64 one
// scales by 2^n with an integer addition instead of a multiplication (the float32 one cannot: its n
// reaches -126, where the result is subnormal).
static inline double exp_half(double d) {
  d = d < -1416.0 ? -1416.0 : d;                         // a NaN stays NaN
  const double magic = 6755399441055744.0;               // 1.5 * 2^52: adding it rounds to an integer
  const double t = d * (0.5 * 1.4426950408889634) + magic;
  const double n = t - magic;
  const double r2 = (d - n * (2.0 * 0.693147180369123816490)) - n * (2.0 * 1.90821492927058770002e-10);
  const double c11 = 2.5114843504698106e-08 / 2048.0, c10 = 2.7632601367093557e-07 / 1024.0,
    c9 = 2.755722496377128e-06 / 512.0, c8 = 2.480148550055552e-05 / 256.0, c7 = 0.0001984126990925081 / 128.0,
    c6 = 0.0013888888952337795 / 64.0, c5 = 0.0083333333333095 / 32.0, c4 = 0.04166666666648792 / 16.0,
    c3 = 0.16666666666666702 / 8.0;
  const double x2 = r2 * r2, x4 = x2 * x2;
  const double q9 = c10 + c11 * r2, q7 = c8 + c9 * r2, q5 = c6 + c7 * r2, q3 = c4 + c5 * r2;
  const double s7 = q7 + q9 * x2, s3 = q3 + q5 * x2;
  const double tail = s3 + s7 * x4;          // c4 + c5 r + ... + c11 r^7
  double p = c3 + tail * r2;
  p = p * r2 + 0.5000000000000019 / 4.0; p = p * r2 + 0.5; p = p * r2 + 1.0;
  // p 2^n by adding n to p's exponent field, exact as the multiplication: n >= -1021 and p > 0.7 keep
  // the result normal
  uint64_t bits, magic_bits, p_bits;
  std::memcpy(&bits, &t, 8);
  std::memcpy(&magic_bits, &magic, 8);
  std::memcpy(&p_bits, &p, 8);
  const uint64_t out_bits = p_bits + ((bits - magic_bits) << 52);
  double out;
  std::memcpy(&out, &out_bits, 8);
  return d == d ? out : d;        // a NaN argument stays NaN whatever its payload did to the exponent
}

static inline float exp_half(float d) {
  d = d < -174.0f ? -174.0f : d;
  const float magic = 12582912.0f;                         // 1.5 * 2^23
  const float t = d * (0.5f * 1.44269504f) + magic;
  const float n = t - magic;
  const float r2 = (d - n * (2.0f * 0.693359375f)) - n * (2.0f * -2.12194440e-4f);
  float p = 0.0013888889225199819f / 64.0f;
  p = p * r2 + 0.008375070057809353f / 32.0f; p = p * r2 + 0.0416666679084301f / 16.0f;
  p = p * r2 + 0.16666415333747864f / 8.0f; p = p * r2 + 0.5f / 4.0f; p = p * r2 + 0.5f; p = p * r2 + 1.0f;
  int32_t bits, magic_bits;
  std::memcpy(&bits, &t, 4);
  std::memcpy(&magic_bits, &magic, 4);
  const int32_t scale_bits = (bits - magic_bits + 127) << 23;   // the low bits of t hold n
  float scale;
  std::memcpy(&scale, &scale_bits, 4);
  return p * scale;
}

// ---- ISO 8608 road noise, drawn as jaxsusp.road.track_noise draws it with jax.random ----
// Sample m of track tr is jax.random.normal(fold_in(key, m / 128), (128, n_tracks), float32)[m % 128, tr]:
// threefry2x32 (20 rounds, JAX's rotations and key schedule) of the block key fold_in(key, j) =
// threefry(key, (0, j)) at the counter (0, (m % 128) n_tracks + tr), the two output words xor-ed (JAX's
// partitionable random_bits), the 23 high bits as a uniform in [-1, 1) and sqrt(2) erfinv of it with the
// single-precision polynomial of XLA's ErfInv (M. Giles). The bits are JAX's exactly (tested); the
// normals agree to float32 rounding (the logarithm is this file's own, XLA's is its own).
#define JAXSUSP_ROTL(X, R) (((X) << (R)) | ((X) >> (32 - (R))))
#define JAXSUSP_MIX(X0, X1, R) do { X0 += X1; X1 = JAXSUSP_ROTL(X1, R); X1 ^= X0; } while (0)
#define JAXSUSP_THREEFRY(K0, K1, X0, X1)                                                                 \
  do {                                                                                                   \
    const uint32_t k2_ = (K0) ^ (K1) ^ 0x1BD11BDAu;                                                      \
    X0 += (K0); X1 += (K1);                                                                              \
    JAXSUSP_MIX(X0, X1, 13); JAXSUSP_MIX(X0, X1, 15); JAXSUSP_MIX(X0, X1, 26); JAXSUSP_MIX(X0, X1, 6);   \
    X0 += (K1); X1 += k2_ + 1u;                                                                          \
    JAXSUSP_MIX(X0, X1, 17); JAXSUSP_MIX(X0, X1, 29); JAXSUSP_MIX(X0, X1, 16); JAXSUSP_MIX(X0, X1, 24);  \
    X0 += k2_; X1 += (K0) + 2u;                                                                          \
    JAXSUSP_MIX(X0, X1, 13); JAXSUSP_MIX(X0, X1, 15); JAXSUSP_MIX(X0, X1, 26); JAXSUSP_MIX(X0, X1, 6);   \
    X0 += (K0); X1 += (K1) + 3u;                                                                         \
    JAXSUSP_MIX(X0, X1, 17); JAXSUSP_MIX(X0, X1, 29); JAXSUSP_MIX(X0, X1, 16); JAXSUSP_MIX(X0, X1, 24);  \
    X0 += (K1); X1 += k2_ + 4u;                                                                          \
    JAXSUSP_MIX(X0, X1, 13); JAXSUSP_MIX(X0, X1, 15); JAXSUSP_MIX(X0, X1, 26); JAXSUSP_MIX(X0, X1, 6);   \
    X0 += k2_; X1 += (K0) + 5u;                                                                          \
  } while (0)

// log(x) for normal x > 0 (Cephes' logf: the mantissa in [sqrt(1/2), sqrt(2)), a degree-8 polynomial).
static inline float log_positive(float x) {
  int32_t bits;
  std::memcpy(&bits, &x, 4);
  int32_t e = ((bits >> 23) & 0xff) - 126;
  const int32_t mb = (bits & 0x007fffff) | 0x3f000000;            // mantissa in [0.5, 1)
  float m;
  std::memcpy(&m, &mb, 4);
  const bool low = m < 0.707106781f;
  e = low ? e - 1 : e;
  const float f = low ? (m + m) - 1.0f : m - 1.0f;
  const float z = f * f;
  float p = 7.0376836292e-2f;
  p = p * f - 1.1514610310e-1f; p = p * f + 1.1676998740e-1f; p = p * f - 1.2420140846e-1f;
  p = p * f + 1.4249322787e-1f; p = p * f - 1.6668057665e-1f; p = p * f + 2.0000714765e-1f;
  p = p * f - 2.4999993993e-1f; p = p * f + 3.3333331174e-1f;
  const float fe = static_cast<float>(e);
  float y = f * (z * p);
  y = y + fe * -2.12194440e-4f;
  y = y - 0.5f * z;
  return (f + y) + fe * 0.693359375f;
}

// One standard normal from 32 random bits, as jax.random.normal maps them (float32), in two parts: the
// uniform x in (-1, 1), w = -log1p(-x^2) (as log(1 + y) y / ((1 + y) - 1), exact where 1 + y rounds:
// Goldberg) and erfinv's central polynomial (w < 5, 99.7 % of draws) in vector code; the tail (w >= 5)
// by normal_tail for the few lanes that need it.
#define JAXSUSP_NORMAL_CENTRAL(BITS, X, W, Z)                                                            \
  do {                                                                                                   \
    const uint32_t fb_ = ((BITS) >> 9) | 0x3f800000u;                                                    \
    float f_;                                                                                            \
    std::memcpy(&f_, &fb_, 4);                                                                           \
    const float lo_ = -0.99999994f;                     /* nextafter(-1, 0) */                            \
    X = maxv((f_ - 1.0f) * 2.0f + lo_, lo_);                                                             \
    const float y_ = -(X * X), u_ = 1.0f + y_;                                                           \
    W = u_ == 1.0f ? -y_ : -(log_positive(u_) * (y_ / (u_ - 1.0f)));                                     \
    const float t_ = W - 2.5f;                                                                           \
    float p_ = 2.81022636e-08f;                                                                          \
    p_ = 3.43273939e-07f + p_ * t_; p_ = -3.5233877e-06f + p_ * t_; p_ = -4.39150654e-06f + p_ * t_;     \
    p_ = 0.00021858087f + p_ * t_; p_ = -0.00125372503f + p_ * t_; p_ = -0.00417768164f + p_ * t_;       \
    p_ = 0.246640727f + p_ * t_; p_ = 1.50140941f + p_ * t_;                                             \
    Z = 1.41421354f * (p_ * X);                                                                          \
  } while (0)

static inline float normal_tail(float x, float w) {
  const float t = std::sqrt(w) - 3.0f;
  float p = -0.000200214257f;
  p = 0.000100950558f + p * t; p = 0.00134934322f + p * t; p = -0.00367342844f + p * t;
  p = 0.00573950773f + p * t; p = -0.0076224613f + p * t; p = 0.00943887047f + p * t;
  p = 1.00167406f + p * t; p = 2.83297682f + p * t;
  return 1.41421354f * (p * x);
}

// The road of a tile generated inside the rollout (jaxsusp.road.ISO8608Stream): per lane the key, the
// block key, the OU coefficients a, b and the tracks' last value; for the delayed layout a ring of the
// front tracks' last H samples and the rear wheels' delay (whole samples and fraction).
template <typename T>
struct RoadTile {
  uint32_t *key0, *key1, *bk0, *bk1;
  int32_t* whole;
  T *a, *b, *frac, *last, *ring;
  float *xs, *ws, *zs;            // scratch: the uniforms, w and the normals of one track
  int nt, H;
};

// The buffers behind a RoadTile (nt = 0: no road generated) and the loading of lane j's car b.
template <typename T>
struct RoadBuf {
  Rows<uint32_t> rk;
  Rows<int32_t> rw;
  Rows<T> rc, rl, rr;
  Rows<float> rs;
  RoadTile<T> view;
  RoadBuf(int nt, int H)
      : rk(nt ? 4 * TILE : 1), rw(nt ? TILE : 1), rc(nt ? 3 * TILE : 1), rl(nt ? nt * TILE : 1),
        rr(nt == 2 ? static_cast<size_t>(2 * H) * TILE : 1), rs(3 * TILE),
        view{rk.data(), rk.data() + TILE, rk.data() + 2 * TILE, rk.data() + 3 * TILE, rw.data(), rc.data(),
             rc.data() + TILE, rc.data() + 2 * TILE, rl.data(), rr.data(), rs.data(), rs.data() + TILE,
             rs.data() + 2 * TILE, nt, H} {}
  // the road starts flat (ISO8608Stream.init, .first)
  void load(int j, int64_t b, int64_t B, const uint32_t* keys, const T* consts, const int32_t* whole) {
    view.key0[j] = keys[b];
    view.key1[j] = keys[B + b];
    view.whole[j] = whole[b];
    for (int i = 0; i < 3; i++) rc[i * TILE + j] = consts[i * B + b];
    for (int i = 0; i < view.nt; i++) view.last[i * TILE + j] = T(0);
  }
  void flat() { std::fill(rr.begin(), rr.end(), T(0)); }
};

// A rear wheel's height between the front track's samples `whole` and `whole + 1` behind (fraction fr
// of the way to the older one): the one formula of road_next and of the adjoint's replay (adjoint.h),
// which rebuilds the rear wheels from the front tracks the gradient's forward pass stored.
template <typename T>
static inline T rear_height(T fr, T newer, T older) {
  return (T(1) - fr) * newer + fr * older;
}

// The road at sample m + 1 into qb (4, TILE), from the tracks at sample m: q[m + 1] = a q[m] + b xi[m]
// per track, the rear wheels interpolated in the front tracks' history (ISO8608Stream.chunk).
template <typename T>
static void road_next(const RoadTile<T>& r, int64_t m, T* __restrict qb) {
  const uint32_t block = static_cast<uint32_t>(m / 128), base = static_cast<uint32_t>((m % 128) * r.nt);
  if (m % 128 == 0) {
#pragma omp simd
    for (int j = 0; j < TILE; j++) {
      uint32_t x0 = 0u, x1 = block;
      JAXSUSP_THREEFRY(r.key0[j], r.key1[j], x0, x1);
      r.bk0[j] = x0;
      r.bk1[j] = x1;
    }
  }
  for (int tr = 0; tr < r.nt; tr++) {
    T* last = r.last + tr * TILE;
    float *xs = r.xs, *ws = r.ws, *zs = r.zs;
#pragma omp simd
    for (int j = 0; j < TILE; j++) {
      uint32_t x0 = 0u, x1 = base + static_cast<uint32_t>(tr);
      JAXSUSP_THREEFRY(r.bk0[j], r.bk1[j], x0, x1);
      float x, w, z;
      JAXSUSP_NORMAL_CENTRAL(x0 ^ x1, x, w, z);
      xs[j] = x;
      ws[j] = w;
      zs[j] = z;
    }
    for (int j = 0; j < TILE; j++)
      if (ws[j] >= 5.0f) zs[j] = normal_tail(xs[j], ws[j]);
#pragma omp simd
    for (int j = 0; j < TILE; j++) last[j] = r.a[j] * last[j] + r.b[j] * static_cast<T>(zs[j]);
  }
  if (r.nt == 4) {
    for (int i = 0; i < 4; i++)
      for (int j = 0; j < TILE; j++) qb[i * TILE + j] = r.last[i * TILE + j];
    return;
  }
  const int H = r.H, slot = static_cast<int>((m + 1) % H);
  T* ring = r.ring;
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    const T l0 = r.last[j], l1 = r.last[TILE + j];
    ring[(2 * slot) * TILE + j] = l0;
    ring[(2 * slot + 1) * TILE + j] = l1;
    int s0 = slot - r.whole[j];
    s0 = s0 < 0 ? s0 + H : s0;
    int s1 = s0 - 1;
    s1 = s1 < 0 ? s1 + H : s1;
    const T fr = r.frac[j];
    qb[j] = l0;
    qb[TILE + j] = l1;
    qb[2 * TILE + j] = rear_height(fr, ring[(2 * s0) * TILE + j], ring[(2 * s1) * TILE + j]);
    qb[3 * TILE + j] = rear_height(fr, ring[(2 * s0 + 1) * TILE + j], ring[(2 * s1 + 1) * TILE + j]);
  }
}

// ---- the controllers' laws, one control instant of a tile: U (4, TILE) from the state X (14, TILE) ----

// Their constants Cp are rows of TILE lanes. With `uni` (every lane's constants equal, the usual case of
// one controller over many roads: Tile::set_uniform checks each tile once as it is loaded) every lane
// reads lane 0's, which the compiler broadcasts once per row instead of streaming the rows through the
// cache: PSMC's 134 rows are 69 KB per float64 tile, more than the core's L1 data cache. The same
// values, the same results.
#define JAXSUSP_CJ (uni ? 0 : j)

// Skyhook (skyhook.py): U_i = -c_sky dz_i (+ c1 (dz_i - dzu_i) in the ideal form), clipped to u_max.
template <typename T, bool ideal, bool uni>
static void skyhook_update(const T* __restrict Cp, const T* __restrict X, T* __restrict U) {
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    const T vb0 = X[7 * TILE + j], vb1 = X[8 * TILE + j], vb2 = X[9 * TILE + j];
    const T csky = Cp[SK_CSKY * TILE + JAXSUSP_CJ], c1 = Cp[SK_C1 * TILE + JAXSUSP_CJ],
            umax = Cp[SK_UMAX * TILE + JAXSUSP_CJ];
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) {
      const T dz = Cp[(SK_P + 3 * i) * TILE + JAXSUSP_CJ] * vb0 + Cp[(SK_P + 3 * i + 1) * TILE + JAXSUSP_CJ] * vb1 +
                   Cp[(SK_P + 3 * i + 2) * TILE + JAXSUSP_CJ] * vb2;
      T u = -csky * dz;
      if (ideal) u = u + c1 * (dz - X[(10 + i) * TILE + j]);
      U[i * TILE + j] = clipv(u, umax);
    }
  }
}

// LQR (lqr.py): U = clip(-K [x; q]), K (4, 18). Row by row over [x; q], the lanes innermost: one
// multiply-add pass over the tile per gain entry.
template <typename T, bool uni>
static void lqr_update(const T* __restrict Cp, const T* __restrict X, const T* __restrict Q0, T* __restrict U) {
  for (int i = 0; i < 4; i++) {
    T* u = U + i * TILE;
#pragma omp simd
    for (int j = 0; j < TILE; j++) u[j] = T(0);
    for (int k = 0; k < 18; k++) {
      const T* g = Cp + (LQ_K + 18 * i + k) * TILE;
      const T* xk = k < 14 ? X + k * TILE : Q0 + (k - 14) * TILE;
#pragma omp simd
      for (int j = 0; j < TILE; j++) u[j] += g[JAXSUSP_CJ] * xk[j];
    }
    const T* umax = Cp + LQ_UMAX * TILE;
#pragma omp simd
    for (int j = 0; j < TILE; j++) u[j] = clipv(-u[j], umax[JAXSUSP_CJ]);
  }
}

// Scratch rows of psmc_update (each TILE wide).
constexpr int SC_E = 0, SC_DE = 3, SC_SIG = 6, SC_BASE = 9, SC_D = 12, SC_MAX = 15, SC_SUM = 16, SC_M = 17;
// SC_N2 + o: output o's squared norm of the updated weights (before any projection; the adjoint's
// replay records it with the memberships and D = SC_BASE + o); SC_WB + o: an upper bound of the norm of
// output o's weights (psmc_fuzzy5), +inf (unknown) whenever the weights are loaded
constexpr int SC_AI = SC_M + 6 * MAX_MF, SC_CI = SC_AI + 1, SC_N2 = SC_CI + 1, SC_WB = SC_N2 + 3, SC_N = SC_WB + 3;

// The projection of the adaptive law onto |w| <= M0 (fuzzy.adapt): the rules' weights w (nr, TILE) of the
// cars whose squared norm n2 exceeds M0^2 rescaled onto the ball; sc is scratch (TILE).
template <typename T, bool uni>
static void project_weights(const T* __restrict Cp, const T* __restrict n2, T* __restrict sc, T* __restrict w, int nr) {
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    const T M0 = Cp[PS_M0 * TILE + JAXSUSP_CJ], b2 = M0 * M0;
    sc[j] = n2[j] > b2 ? M0 * (T(1) / std::sqrt(maxv(n2[j], b2))) : T(1);
  }
  for (int r = 0; r < nr; r++) {
    T* wr = w + r * TILE;
#pragma omp simd
    for (int j = 0; j < TILE; j++) wr[j] = wr[j] * sc[j];
  }
}

// The fuzzy system of psmc_update for any number of memberships: loops over memberships and rules with
// the lanes innermost.
template <typename T, bool uni>
static void psmc_fuzzy(const T* __restrict Cp, T* __restrict S, T* __restrict So, T* __restrict Z, int n, T hc) {
  const int nr = n * n, CEN = PS_CEN, WID = PS_CEN + 6 * n;
  T* mn = Z + SC_MAX * TILE;      // the smallest z^2: the largest membership
  T* sm = Z + SC_SUM * TILE;
  for (int o = 0; o < 3; o++) {
    for (int in = 0; in < 2; in++) {
      const T* x = Z + (in == 0 ? SC_E + o : SC_DE + o) * TILE;
      T* m = Z + (SC_M + (2 * o + in) * MAX_MF) * TILE;
      for (int k = 0; k < n; k++) {
        const T* p = Cp + (CEN + (2 * o + in) * n + k) * TILE;
        const T* iq = Cp + (WID + (2 * o + in) * n + k) * TILE;    // 1 / width (native.py)
        T* mk = m + k * TILE;
#pragma omp simd
        for (int j = 0; j < TILE; j++) {
          const T z = (x[j] - p[JAXSUSP_CJ]) * iq[JAXSUSP_CJ];
          const T zz = z * z;
          mk[j] = zz;
          mn[j] = k == 0 ? zz : minv(mn[j], zz);
        }
      }
#pragma omp simd
      for (int j = 0; j < TILE; j++) sm[j] = T(0);
      for (int k = 0; k < n; k++) {
        T* mk = m + k * TILE;
#pragma omp simd
        for (int j = 0; j < TILE; j++) {
          const T v = exp_half(mn[j] - mk[j]);
          mk[j] = v;
          sm[j] += v;
        }
      }
#pragma omp simd
      for (int j = 0; j < TILE; j++) sm[j] = T(1) / sm[j];
      for (int k = 0; k < n; k++) {
        T* mk = m + k * TILE;
#pragma omp simd
        for (int j = 0; j < TILE; j++) mk[j] = mk[j] * sm[j];
      }
    }
    // one pass over the rules, mu_(i n + k) = m_e,i m_de,k: D_hat = sum_r w_r mu_r with the weights
    // before the update, as sum_i m_e,i (sum_k w_(i n + k) m_de,k), and the adaptive law
    // w_r += (lambda h sigma m_e,i) m_de,k, with the new norm (three multiply-adds per rule)
    const T* me = Z + (SC_M + (2 * o) * MAX_MF) * TILE;
    const T* mde = Z + (SC_M + (2 * o + 1) * MAX_MF) * TILE;
    const T* sg = Z + (SC_SIG + o) * TILE;
    const T* rate = Cp + PS_RATE * TILE;
    const T* w = S + (PSS_W + o * nr) * TILE;
    T* wn = (So ? So : S) + (PSS_W + o * nr) * TILE;      // in place without So
    T* acc = mn;
    T* n2 = Z + (SC_N2 + o) * TILE;
    T* ai = Z + SC_AI * TILE;
    T* ci = Z + SC_CI * TILE;
#pragma omp simd
    for (int j = 0; j < TILE; j++) { acc[j] = T(0); n2[j] = T(0); }
    for (int i = 0; i < n; i++) {
      const T* a = me + i * TILE;
#pragma omp simd
      for (int j = 0; j < TILE; j++) { ci[j] = ((hc * rate[JAXSUSP_CJ]) * sg[j]) * a[j]; ai[j] = T(0); }
      for (int k = 0; k < n; k++) {
        const T* b = mde + k * TILE;
        const T* wr = w + (i * n + k) * TILE;
        T* wnr = wn + (i * n + k) * TILE;
#pragma omp simd
        for (int j = 0; j < TILE; j++) {
          const T wo = wr[j];
          ai[j] += wo * b[j];
          const T v = wo + ci[j] * b[j];
          wnr[j] = v;
          n2[j] += v * v;
        }
      }
#pragma omp simd
      for (int j = 0; j < TILE; j++) acc[j] += a[j] * ai[j];
    }
    T* D = Z + (SC_BASE + o) * TILE;        // base + D_hat + eta sat (in the SC_D row)
    const T* eta_sw = Z + (SC_D + o) * TILE;
    int project = 0;
#pragma omp simd reduction(| : project)
    for (int j = 0; j < TILE; j++) {
      D[j] = (D[j] + acc[j]) + eta_sw[j];
      const T M0 = Cp[PS_M0 * TILE + JAXSUSP_CJ];
      project |= int(n2[j] > M0 * M0);
    }
    if (project) project_weights<T, uni>(Cp, n2, acc, wn, nr);   // rarely active: only then a pass to rescale
  }
}

// The 5 normalised memberships M[k] of input value XV, row ROW (= 2 output + input) of the centres and
// reciprocal widths, for lane j: exp(-(x - p)^2 / (2 q^2)) over their largest, divided by their sum, as
// exp_half(min z^2 - z^2). A macro for the reason of JAXSUSP_DERIV (a function taking the
// lane's small array by address stops GCC).
#define JAXSUSP_MEMBERSHIPS5(XV, ROW, M)                                                                 \
  do {                                                                                                   \
    const T x_ = (XV);                                                                                   \
    T zz_[5], mn_ = T(0), sum_ = T(0);                                                                   \
    _Pragma("GCC unroll 5") for (int k_ = 0; k_ < 5; k_++) {                                             \
      const T p_ = Cp[(CEN + (ROW) * 5 + k_) * TILE + JAXSUSP_CJ];                                       \
      const T z_ = (x_ - p_) * Cp[(WID + (ROW) * 5 + k_) * TILE + JAXSUSP_CJ];                           \
      zz_[k_] = z_ * z_;                                                                                 \
      mn_ = k_ == 0 ? zz_[k_] : minv(mn_, zz_[k_]);                                                      \
    }                                                                                                    \
    _Pragma("GCC unroll 5") for (int k_ = 0; k_ < 5; k_++) {                                             \
      M[k_] = exp_half(mn_ - zz_[k_]);                                                                   \
      sum_ += M[k_];                                                                                     \
    }                                                                                                    \
    const T r_ = T(1) / sum_;                                                                            \
    _Pragma("GCC unroll 5") for (int k_ = 0; k_ < 5; k_++) M[k_] = M[k_] * r_;                           \
  } while (0)

// The fuzzy system of psmc_update for the article's 5 memberships per input, fused: per output one lane
// loop holds a car's 10 memberships in registers through the normalisation, the estimate and the
// adaptive law (the operations of psmc_fuzzy; the weights' squared norm summed per row of 5, then over
// the rows). With `record` (the adjoint's replay) the memberships are stored at M (6 rows of 5: output
// o's e then de), the updated weights go to So and the squared norms to SC_N2 (0 where no lane of the
// tile can project: what adjoint.h reads as "not projected"); the plain rollout stores no memberships
// and updates the weights in place (a second buffer would add its 600 bytes per car to the cache
// traffic: measured 14 % slower in float64).
// The squared norm (25 multiply-adds per output) is summed only where the projection may act: each
// lane carries an upper bound of each output's weight norm (SC_WB; |w + c m0 m1'| <= |w| + |c|, the
// memberships being nonnegative of sum 1), and the norms are taken in a pass of their own only on a tile
// where a lane's bound comes within 1e-6 of M0 (or is unknown, as after loading the weights, or NaN),
// resetting the bounds to the norms. The projections, so the results, are those of summing every
// step; with the article's M0 = 10 no bound reaches it in a run of thousands of steps.
// The lane loop carries no integer reduction (the projection's test is a loop of its own), so GCC
// vectorises it 4 doubles (8 floats) wide instead of 8 (two registers per value): a quarter of the stack
// spills per lane. Measured alone against the kernel before these changes (bench_psmc_parts.py): float32
// 20-22 against 26-28 ns per car and control instant; float64 unchanged within this VM's noise (53-58
// either way; a variant 8 doubles wide with the bound was slower). GCC's scheduling pass before register
// allocation (off by default on x86), pressure-aware, spreads the 30 exponentials' independent
// multiply-add chains so that more of them are in flight: 11 % faster alone in float64 when it was
// added; the same flags for the whole file made the passive car about 6 % slower in float32, so they
// are this function's only.
template <typename T, bool record, bool uni>
__attribute__((optimize("schedule-insns", "sched-pressure")))
static void psmc_fuzzy5(const T* __restrict Cp, T* __restrict S, T* __restrict So, T* __restrict Z,
                        T* __restrict M, T hc) {
  constexpr int n = 5, nr = 25, CEN = PS_CEN, WID = PS_CEN + 6 * n;
  for (int o = 0; o < 3; o++) {
    const T* e = Z + (SC_E + o) * TILE;
    const T* de = Z + (SC_DE + o) * TILE;
    const T* sg = Z + (SC_SIG + o) * TILE;
    const T* eta_sw = Z + (SC_D + o) * TILE;
    T* D = Z + (SC_BASE + o) * TILE;
    T* n2row = Z + (SC_N2 + o) * TILE;
    const T* w = S + (PSS_W + o * nr) * TILE;
    T* wn = (record ? So : S) + (PSS_W + o * nr) * TILE;
    T* wb = Z + (SC_WB + o) * TILE;
#pragma omp simd
    for (int j = 0; j < TILE; j++) {
      T m0[n], m1[n];
      JAXSUSP_MEMBERSHIPS5(e[j], 2 * o, m0);
      JAXSUSP_MEMBERSHIPS5(de[j], 2 * o + 1, m1);
      if (record) {
#pragma GCC unroll 5
        for (int k = 0; k < n; k++) {
          M[((2 * o) * n + k) * TILE + j] = m0[k];
          M[((2 * o + 1) * n + k) * TILE + j] = m1[k];
        }
      }
      const T c = (hc * Cp[PS_RATE * TILE + JAXSUSP_CJ]) * sg[j];
      T acc = T(0);
#pragma GCC unroll 5
      for (int i = 0; i < n; i++) {
        const T ci = c * m0[i];
        T ai = T(0);
#pragma GCC unroll 5
        for (int k = 0; k < n; k++) {
          const T wo = w[(i * n + k) * TILE + j];
          ai += wo * m1[k];
          wn[(i * n + k) * TILE + j] = wo + ci * m1[k];
        }
        acc += m0[i] * ai;
      }
      D[j] = (D[j] + acc) + eta_sw[j];
      // |w + c m0 m1'| <= |w| + |c| |m0| |m1| <= |w| + |c|, with room for the roundings
      wb[j] = (wb[j] + std::fabs(c)) * T(1.0 + 32.0 * std::numeric_limits<T>::epsilon());
    }
    // the squared norms only where a lane's bound comes near M0
    int exact = 0;
#pragma omp simd reduction(| : exact)
    for (int j = 0; j < TILE; j++) {
      const T M0 = Cp[PS_M0 * TILE + JAXSUSP_CJ];
      exact |= int(!(wb[j] < M0 * T(1.0 - 1e-6)));
    }
    if (!exact) {
      if (record) std::fill_n(n2row, TILE, T(0));   // the record's "not projected" (adjoint.h reads it so)
      continue;
    }
#pragma omp simd
    for (int j = 0; j < TILE; j++) {
      T ni[n];
#pragma GCC unroll 5
      for (int i = 0; i < n; i++) {
        T nr_ = T(0);
#pragma GCC unroll 5
        for (int k = 0; k < n; k++) nr_ += wn[(i * n + k) * TILE + j] * wn[(i * n + k) * TILE + j];
        ni[i] = nr_;
      }
      n2row[j] = ((ni[0] + ni[1]) + (ni[2] + ni[3])) + ni[4];
    }
    int project = 0;
#pragma omp simd reduction(| : project)
    for (int j = 0; j < TILE; j++) {
      const T M0 = Cp[PS_M0 * TILE + JAXSUSP_CJ];
      project |= int(n2row[j] > M0 * M0);
    }
    if (project) project_weights<T, uni>(Cp, n2row, Z + SC_SUM * TILE, wn, nr);
    // the new bounds: the norm (at most M0 after a projection), with room for the roundings
#pragma omp simd
    for (int j = 0; j < TILE; j++) {
      const T M0 = Cp[PS_M0 * TILE + JAXSUSP_CJ];
      wb[j] = std::sqrt(minv(n2row[j], M0 * M0)) * T(1.0 + 64.0 * std::numeric_limits<T>::epsilon());
    }
  }
}

// PSMC (psmc.py: PSMC.update, fuzzy.py). The nominal model's suspension forces in one lane loop per
// corner (to the SC_M rows, free until the fuzzy system runs; its deflections to the next four, for the
// anti-roll bars' forces added in a loop of their own), the sliding variable and the predictive
// law in one per output, then the fuzzy system. The short loops are what makes them fast: fused into
// one lane loop of some 300 instructions (more than the core's reorder window), the square roots' and
// divisions' latencies were not hidden behind the next lanes' work, and this function (without the
// fuzzy system) took about 45 % longer (float64, 23-28 against 16-19 ns per car and control instant).
// The controller's state S (NS rows) is updated in place, or, where the adjoint's replay gives M and So
// (its record's slots), written to So (every row of it) with the memberships to M.
template <typename T, bool lowpass, bool sat, bool uni>
static void psmc_update(const T* __restrict Cp, T* __restrict S, T* __restrict So, const T* __restrict X,
                        T* __restrict U, T* __restrict Z, T* __restrict M, int n, T hc, T meps) {
  T* Sn = So ? So : S;
  // the nominal model's suspension forces F(d, v), U = 0, to SC_M + corner, its deflections to SC_M + 4 + corner
  for (int i = 0; i < 4; i++) {
#pragma omp simd
    for (int j = 0; j < TILE; j++) {
      T d = T(0), v = T(0);
#pragma GCC unroll 3
      for (int k = 0; k < 3; k++) {
        d += Cp[(PS_PM + 3 * i + k) * TILE + JAXSUSP_CJ] * X[k * TILE + j];
        v += Cp[(PS_PM + 3 * i + k) * TILE + JAXSUSP_CJ] * X[(7 + k) * TILE + j];
      }
      d = d - X[(3 + i) * TILE + j];
      v = v - X[(10 + i) * TILE + j];
      const T av = std::fabs(v);
      Z[(SC_M + i) * TILE + j] = Cp[PS_KS * TILE + JAXSUSP_CJ] * d + Cp[PS_KN * TILE + JAXSUSP_CJ] * (d * d * d) +
                                 Cp[PS_C1 * TILE + JAXSUSP_CJ] * v + Cp[PS_C2 * TILE + JAXSUSP_CJ] * av +
                                 Cp[PS_C3 * TILE + JAXSUSP_CJ] * (v / std::sqrt(av + meps));
      Z[(SC_M + 4 + i) * TILE + j] = d;
    }
  }
  // the model's anti-roll bars: k_af / l^2 (d_1 - d_2) on the front corners, k_ar / l^2 (d_3 - d_4) on the rear
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    const T* dm = Z + (SC_M + 4) * TILE + j;
    const T fa = Cp[PS_ARBF * TILE + JAXSUSP_CJ] * (dm[0] - dm[TILE]);
    const T ra = Cp[PS_ARBR * TILE + JAXSUSP_CJ] * (dm[2 * TILE] - dm[3 * TILE]);
    Z[SC_M * TILE + j] = Z[SC_M * TILE + j] + fa;
    Z[(SC_M + 1) * TILE + j] = Z[(SC_M + 1) * TILE + j] - fa;
    Z[(SC_M + 2) * TILE + j] = Z[(SC_M + 2) * TILE + j] + ra;
    Z[(SC_M + 3) * TILE + j] = Z[(SC_M + 3) * TILE + j] - ra;
  }
  const T* Fr = Z + SC_M * TILE;
  for (int o = 0; o < 3; o++) {
#pragma omp simd
    for (int j = 0; j < TILE; j++) {
      T ddyr = T(0);
      if (lowpass) {
        T yw = T(0);
#pragma GCC unroll 4
        for (int i = 0; i < 4; i++) yw += Cp[(PS_PINV + 4 * o + i) * TILE + JAXSUSP_CJ] * X[(3 + i) * TILE + j];
        const T om = Cp[PS_OM * TILE + JAXSUSP_CJ], zeta = Cp[PS_ZETA * TILE + JAXSUSP_CJ];
        ddyr = om * om * (yw - S[(PSS_YR + o) * TILE + j]) - T(2) * zeta * om * S[(PSS_DYR + o) * TILE + j];
      }
      const T iT = Cp[PS_IT * TILE + JAXSUSP_CJ];          // 1 / T and 1 / eps (native.py)
      const T yr = S[(PSS_YR + o) * TILE + j], dyr = S[(PSS_DYR + o) * TILE + j];
      const T e = X[o * TILE + j] - yr, de = X[(7 + o) * TILE + j] - dyr;
      const T int_e = S[(PSS_INT + o) * TILE + j] + hc * e;
      const T k1 = Cp[(PS_K1 + o) * TILE + JAXSUSP_CJ], k0 = Cp[(PS_K0 + o) * TILE + JAXSUSP_CJ];
      const T sigma = de + k1 * e + k0 * int_e;
      const T zk = k1 * de + k0 * e;
      T fh = T(0);
#pragma GCC unroll 4
      for (int i = 0; i < 4; i++) fh += Cp[(PS_GM + 4 * o + i) * TILE + JAXSUSP_CJ] * Fr[i * TILE + j];
      const T s = sigma * Cp[(PS_IEPS + o) * TILE + JAXSUSP_CJ];
      const T sw = sat ? clipv(s, T(1)) : (s > T(0) ? T(1) : (s < T(0) ? T(-1) : s * T(0)));   // jnp.sign
      Z[(SC_E + o) * TILE + j] = e;
      Z[(SC_DE + o) * TILE + j] = de;
      Z[(SC_SIG + o) * TILE + j] = sigma;
      // the bracket of the law but D_hat, and eta sat(.) added after it (the XLA engine's order)
      Z[(SC_BASE + o) * TILE + j] = ((sigma * iT + fh) + zk) - ddyr;
      Z[(SC_D + o) * TILE + j] = Cp[(PS_ETA + o) * TILE + JAXSUSP_CJ] * sw;
      Sn[(PSS_INT + o) * TILE + j] = int_e;
      // the reference filter: semi-implicit Euler
      const T dyr_new = dyr + hc * ddyr;
      Sn[(PSS_DYR + o) * TILE + j] = dyr_new;
      Sn[(PSS_YR + o) * TILE + j] = lowpass ? yr + hc * dyr_new : yr;
    }
  }
  // fuzzy system (fuzzy.py: firing_strengths, estimate, adapt) per output o and input i (e, de)
  // the memberships to M (6 n rows) and the state to So where given (the adjoint's replay: both or neither)
  if (n == 5) {
    if (M) psmc_fuzzy5<T, true, uni>(Cp, S, So, Z, M, hc);
    else psmc_fuzzy5<T, false, uni>(Cp, S, So, Z, M, hc);
  } else {
    psmc_fuzzy<T, uni>(Cp, S, So, Z, n, hc);
    if (M)
      for (int r = 0; r < 6; r++) std::copy_n(Z + (SC_M + r * MAX_MF) * TILE, n * TILE, M + r * n * TILE);
  }
  // the law: U = clip(-K [.] + c_g dzu)
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    const T b0 = Z[(SC_BASE + 0) * TILE + j], b1 = Z[(SC_BASE + 1) * TILE + j], b2 = Z[(SC_BASE + 2) * TILE + j];
    const T gh = Cp[PS_GH * TILE + JAXSUSP_CJ], umax = Cp[PS_UMAX * TILE + JAXSUSP_CJ];
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) {
      const T ku = Cp[(PS_K + 3 * i) * TILE + JAXSUSP_CJ] * b0 + Cp[(PS_K + 3 * i + 1) * TILE + JAXSUSP_CJ] * b1 +
                   Cp[(PS_K + 3 * i + 2) * TILE + JAXSUSP_CJ] * b2;
      U[i * TILE + j] = clipv(-ku + gh * X[(10 + i) * TILE + j], umax);
    }
  }
}

// One sample of a tile: the derivative there (its accelerations, deflections and their rates, tyre
// deflections and finiteness go to the statistics), then, if `advance`, the RK4 step to the next sample
// with the forces U held. The lanes are the loop; its body is straight-line code on the lane's registers.
template <typename T, bool advance, bool active>
static inline void tile_sample(const T* __restrict P, T* __restrict X, const T* __restrict U, T* __restrict a3,
                               T* __restrict d4, T* __restrict v4, T* __restrict zt4, int32_t* __restrict fin,
                               const T* __restrict qa, const T* __restrict qb, T E, T dt, T h2, T h6) {
  const T half = T(0.5), two = T(2), big = std::numeric_limits<T>::max();
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    const T ks = P[0 * TILE + j], kn = P[1 * TILE + j], kt = P[2 * TILE + j], c1 = P[3 * TILE + j],
            c2 = P[4 * TILE + j], c3 = P[5 * TILE + j], h = P[6 * TILE + j], a = P[7 * TILE + j],
            b = P[8 * TILE + j], im = P[9 * TILE + j], ijy = P[10 * TILE + j], ijx = P[11 * TILE + j],
            imu = P[12 * TILE + j], kaf = P[CAR_ARB * TILE + j], kar = P[(CAR_ARB + 1) * TILE + j];
    T x[NX], y[NX], k1[NX], k2[NX], k3[NX], k4[NX], d[4], v[4], u[4];
    T q0[4], qm[4], q1[4];
#pragma GCC unroll 16
    for (int i = 0; i < NX; i++) x[i] = X[i * TILE + j];
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) { q0[i] = qa[i * TILE + j]; u[i] = active ? U[i * TILE + j] : T(0); }
    JAXSUSP_DERIV(x, q0, u, k1, d, v);
    // what the statistics need (tile_stats, a loop of its own: fused into this one it made the whole
    // step 40% slower)
    int finite = 1;   // an int mask, not a bool: it vectorises
#pragma GCC unroll 16
    for (int i = 0; i < NX; i++) finite &= int(std::fabs(x[i]) <= big);
    fin[j] = finite;
#pragma GCC unroll 3
    for (int i = 0; i < 3; i++) a3[i * TILE + j] = k1[7 + i];
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) {
      d4[i * TILE + j] = d[i];
      if (active) v4[i * TILE + j] = v[i];
      zt4[i * TILE + j] = x[3 + i] - q0[i];
    }
    if (advance) {
#pragma GCC unroll 4
      for (int i = 0; i < 4; i++) { q1[i] = qb[i * TILE + j]; qm[i] = half * (q0[i] + q1[i]); }
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) y[i] = x[i] + h2 * k1[i];
      JAXSUSP_DERIV(y, qm, u, k2, d, v);
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) y[i] = x[i] + h2 * k2[i];
      JAXSUSP_DERIV(y, qm, u, k3, d, v);
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) y[i] = x[i] + dt * k3[i];
      JAXSUSP_DERIV(y, q1, u, k4, d, v);
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) X[i * TILE + j] = x[i] + h6 * (k1[i] + two * k2[i] + two * k3[i] + k4[i]);
    }
  }
}

// The statistics of one sample of a tile (streaming_summary's update): sums of squares and peaks, the
// tyre lift count, the travel excess (if a limit is set), the actuator forces' statistics (`active`) and
// the first diverged step.
template <typename T, bool travel, bool active>
static inline void tile_stats(const T* __restrict P, T* __restrict A, int32_t* __restrict bad,
                              const T* __restrict a3, const T* __restrict d4, const T* __restrict v4,
                              const T* __restrict zt4, const T* __restrict U, const int32_t* __restrict fin,
                              int64_t step, bool on, T tl, T dd, T fl) {
  const T w = on ? T(1) : T(0);
  const T wr = (on && step >= 1) ? T(1) : T(0);     // force differences end at samples k >= 1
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
    if (active) {
      T usq = T(0), dusq = T(0), upk = T(0), pwr = T(0), fex = T(0);
#pragma GCC unroll 4
      for (int i = 0; i < 4; i++) {
        const T u = U[i * TILE + j], du = u - A[(U_PREV + i) * TILE + j], au = std::fabs(u);
        usq += u * u;
        dusq += du * du;
        upk = i == 0 ? au : maxv(upk, au);
        pwr += maxv(u * v4[i * TILE + j], T(0));
        const T ex = maxv(au - fl, T(0));
        fex += ex * ex;
        A[(U_PREV + i) * TILE + j] = u;
      }
      A[U_SQ * TILE + j] += w * usq;
      A[DU_SQ * TILE + j] += wr * dusq;
      A[U_PK * TILE + j] = maxv(A[U_PK * TILE + j], w * upk);
      A[PWR * TILE + j] += w * pwr;
      A[FORCE_EX * TILE + j] += w * fex;
    }
    const int32_t bj = bad[j];
    bad[j] = bj < 0 ? (ok ? bj : k_now) : bj;
  }
}

template <typename T, bool active>
static inline void stats_of(bool travel, const T* P, T* A, int32_t* bad, const T* a3, const T* d4, const T* v4,
                            const T* zt4, const T* U, const int32_t* fin, int64_t step, bool on, T tl, T dd, T fl) {
  if (travel)
    tile_stats<T, true, active>(P, A, bad, a3, d4, v4, zt4, U, fin, step, on, tl, dd, fl);
  else
    tile_stats<T, false, active>(P, A, bad, a3, d4, v4, zt4, U, fin, step, on, tl, dd, fl);
}

// work(first, stride) on min(threads, n_tiles) worker threads, the calling thread among them: worker w
// takes tiles w, w + W, ...
template <typename F>
static void run_workers(int64_t threads, int64_t n_tiles, const F& work) {
  const int64_t W = std::max<int64_t>(1, std::min<int64_t>(threads, n_tiles));
  std::vector<std::thread> pool;
  for (int64_t w = 1; w < W; w++) pool.emplace_back(work, w, W);
  work(0, W);
  for (auto& t : pool) t.join();
}

// What one run's samples share: the step, the controller's kind and options, the statistics' limits.
template <typename T>
struct Run {
  Chains<T> f;
  T h, h2, h6, E, tl, dd, fl, hc, meps;
  int64_t k0, n_sub;
  int kind, nmf;
  bool active, travel, ideal, lowpass, sat;
};

// One tile's working set (TILE lanes): state X, accumulators A, filter registers Fl, car constants P,
// the road at this sample and the next (qa, qb), the sample's accelerations, deflections and rates, the
// held force U, the controller's constants Cp, state S and scratch Z.
template <typename T>
struct Tile {
  Rows<T> X, A, Fl, P, qa, qb, a3, d4, v4, zt4, U, Cp, S, Z;
  Rows<int32_t> bad, fin;
  T* yout = nullptr;                 // where run_sample writes the chains' outputs (the adjoint's replay)
  T* mout = nullptr;                 // and PSMC's memberships (6 n_mf rows)
  T *s_in = nullptr, *s_out = nullptr;   // the replay's PSMC state before / after an update (else S in place)
  bool uniform = false;              // every lane's controller constants equal (set_uniform)
  Tile(int64_t NA, int64_t NSEC, int64_t NCP, int64_t NS, int kind)
      : X(NX * TILE), A(NA * TILE), Fl(std::max<int64_t>(NSEC, 1) * 2 * TILE), P(NC * TILE), qa(4 * TILE),
        qb(4 * TILE), a3(3 * TILE), d4(4 * TILE), v4(4 * TILE), zt4(4 * TILE), U(4 * TILE),
        Cp(std::max<int64_t>(NCP, 1) * TILE), S(std::max<int64_t>(NS, 1) * TILE), Z(kind == PSMC ? SC_N * TILE : 1),
        bad(TILE), fin(TILE) {}
  // PSMC's bounds of its weights' norms unknown (psmc_fuzzy5): whenever the weights are loaded
  void forget_weight_bounds() {
    if (Z.size() > 1) std::fill_n(Z.data() + SC_WB * TILE, 3 * TILE, std::numeric_limits<T>::infinity());
  }
  // once the tile's constants are loaded: whether the controllers may read lane 0's for every lane (a NaN
  // constant compares unequal, so such a tile keeps its own rows)
  void set_uniform(int64_t NCP) {
    uniform = true;
    for (int64_t r = 0; r < NCP && uniform; r++)
      for (int j = 1; j < TILE; j++) uniform = uniform && Cp[r * TILE + j] == Cp[r * TILE];
  }
};

// Sample `step` of a tile, the road at it in qa and (unless `last`) at the next one in qb: a control
// instant updates the held force, then the statistics of the sample, and (unless `last`) the RK4 step.
template <typename T>
static void run_sample(const Run<T>& r, Tile<T>& t, int64_t step, bool last) {
  T *Xp = t.X.data(), *Ap = t.A.data(), *Fp = t.Fl.data(), *Pp = t.P.data(), *Up = t.U.data();
  T *qap = t.qa.data(), *qbp = t.qb.data(), *a3p = t.a3.data(), *d4p = t.d4.data(), *v4p = t.v4.data();
  T* zt4p = t.zt4.data();
  int32_t *badp = t.bad.data(), *finp = t.fin.data();
  const bool on = step >= r.k0;
  if (!last && r.active && step % r.n_sub == 0) {   // the last sample keeps the held command
    with_flag(t.uniform, [&](auto uni) {
      constexpr bool U1 = decltype(uni)::value;
      if (r.kind == SKYHOOK) {
        if (r.ideal) skyhook_update<T, true, U1>(t.Cp.data(), Xp, Up);
        else skyhook_update<T, false, U1>(t.Cp.data(), Xp, Up);
      } else if (r.kind == LQR) {
        lqr_update<T, U1>(t.Cp.data(), Xp, qap, Up);
      } else {
        // the state in place in S, or from and to the buffers the adjoint's replay names
        T* si = t.s_in ? t.s_in : t.S.data();
        T* so = t.s_in ? t.s_out : nullptr;
        with_flags(r.lowpass, r.sat, [&](auto lp, auto sat) {
          psmc_update<T, decltype(lp)::value, decltype(sat)::value, U1>(t.Cp.data(), si, so, Xp, Up, t.Z.data(),
                                                                         t.mout, r.nmf, r.hc, r.meps);
        });
      }
    });
  }
  if (r.active) {
    if (last) tile_sample<T, false, true>(Pp, Xp, Up, a3p, d4p, v4p, zt4p, finp, qap, qbp, r.E, r.h, r.h2, r.h6);
    else tile_sample<T, true, true>(Pp, Xp, Up, a3p, d4p, v4p, zt4p, finp, qap, qbp, r.E, r.h, r.h2, r.h6);
    stats_of<T, true>(r.travel, Pp, Ap, badp, a3p, d4p, v4p, zt4p, Up, finp, step, on, r.tl, r.dd, r.fl);
  } else {
    if (last) tile_sample<T, false, false>(Pp, Xp, Up, a3p, d4p, v4p, zt4p, finp, qap, qbp, r.E, r.h, r.h2, r.h6);
    else tile_sample<T, true, false>(Pp, Xp, Up, a3p, d4p, v4p, zt4p, finp, qap, qbp, r.E, r.h, r.h2, r.h6);
    stats_of<T, false>(r.travel, Pp, Ap, badp, a3p, d4p, v4p, zt4p, Up, finp, step, on, r.tl, r.dd, r.fl);
  }
  filter(Ap, Fp, a3p, on, r.f, t.yout);
}

// The checkpoint rows of a tile (the state at the start of a sample): X, U, A, Fl, S.
template <typename T>
static void checkpoint_io(Tile<T>& t, T* ck, int64_t B, const int64_t* lane, int n, bool save, int64_t NA,
                          int64_t NSEC, int64_t NS) {
  Rows<T>* parts[5] = {&t.X, &t.U, &t.A, &t.Fl, &t.S};
  const int64_t rows[5] = {NX, 4, NA, 2 * NSEC, NS};
  int64_t r0 = 0;
  for (int k = 0; k < 5; k++) {
    T* v = parts[k]->data();
    for (int64_t r = 0; r < rows[k]; r++)
      for (int j = 0; j < TILE; j++) {
        if (save) {
          if (j < n) ck[(r0 + r) * B + lane[j]] = v[r * TILE + j];
        } else {
          v[r * TILE + j] = ck[(r0 + r) * B + lane[j]];
        }
      }
    r0 += rows[k];
  }
}

// The controller's constant rows NCP and state rows NS for its kind; false for an unknown kind or count.
static bool controller_sizes(int64_t kind, int nmf, int64_t* NCP, int64_t* NS) {
  *NCP = 0;
  *NS = 0;
  if (kind == SKYHOOK) *NCP = SK_N;
  else if (kind == LQR) *NCP = LQ_N;
  else if (kind == PSMC) {
    if (nmf < 1 || nmf > MAX_MF) return false;
    *NCP = PS_CEN + 12 * nmf;
    *NS = PSS_W + 3 * nmf * nmf;
  } else if (kind != PASSIVE)
    return false;
  return true;
}

template <ffi::DataType DT>
ffi::Error Rollout(ffi::Buffer<DT> q, ffi::Buffer<DT> x_in, ffi::Buffer<DT> car, ffi::Buffer<DT> acc_in,
                   ffi::Buffer<DT> filt_in, ffi::Buffer<ffi::S32> bad_in, ffi::Buffer<DT> ctl, ffi::Buffer<DT> cst_in,
                   ffi::Buffer<DT> sos, ffi::Buffer<ffi::S32> chains, ffi::Buffer<ffi::S32> start_buf,
                   ffi::Buffer<ffi::U32> rkeys, ffi::Buffer<DT> rconst, ffi::Buffer<ffi::S32> rwhole, double dt,
                   double eps, int64_t k0, double travel_limit, double force_limit, double div_defl,
                   int64_t with_last, int64_t quartic_chain, int64_t quartic_row, int64_t batch_first,
                   int64_t threads, int64_t kind, int64_t n_sub, int64_t flags, int64_t n_mf, double model_eps,
                   int64_t road_tracks, int64_t road_history, int64_t road_steps, int64_t ck_every,
                   ffi::ResultBuffer<DT> x_out, ffi::ResultBuffer<DT> acc_out, ffi::ResultBuffer<DT> filt_out,
                   ffi::ResultBuffer<ffi::S32> bad_out, ffi::ResultBuffer<DT> cst_out,
                   ffi::ResultBuffer<DT> ckpt, ffi::ResultBuffer<DT> tracks) {
  using T = ffi::NativeType<DT>;
  const auto qd = q.dimensions();
  // q (L + 1, 4, B) batch last, or (B, L + 1, 4) batch first (a caller's own layout: no transpose); with
  // road_tracks > 0 the road is generated here (rkeys, rconst, rwhole) and q is not read
  const bool gen = road_tracks > 0;
  if (qd.size() != 3 || qd[batch_first ? 2 : 1] != 4)
    return ffi::Error::InvalidArgument("q must have shape (L + 1, 4, B), or (B, L + 1, 4) with batch_first");
  const int64_t B = x_in.dimensions().size() == 2 ? x_in.dimensions()[1] : 0;
  // the road's batch axis is B or 1 (one road under every car: read with a zero stride, not copied)
  const int64_t L = gen ? road_steps : (batch_first ? qd[1] : qd[0]) - 1;
  const int64_t Bq = gen ? B : (batch_first ? qd[0] : qd[2]);
  if (Bq != B && Bq != 1) return ffi::Error::InvalidArgument("q's batch axis must be B or 1");
  if (x_in.dimensions().size() != 2 || car.dimensions().size() != 2 || acc_in.dimensions().size() != 2 ||
      bad_in.dimensions().size() != 1 || rwhole.dimensions().size() != 1 || start_buf.element_count() < 1 ||
      sos.dimensions().size() != 2 || sos.dimensions()[1] != 5 || chains.dimensions().size() != 2 ||
      chains.dimensions()[1] != 4)
    return ffi::Error::InvalidArgument("x, car, acc (2-D), bad, rwhole (1-D), start, sos (NSEC, 5), chains (NCH, 4)");
  if (gen && start_buf.typed_data()[0] != 0)
    return ffi::Error::InvalidArgument("road generation starts at step 0 (one call for the whole run)");
  if (gen && (!(road_tracks == 2 || road_tracks == 4) || road_history < 2 || rkeys.dimensions().size() != 2 ||
              rkeys.dimensions()[0] != 2 || rkeys.dimensions()[1] != B || rconst.dimensions().size() != 2 ||
              rconst.dimensions()[0] != 3 || rconst.dimensions()[1] != B || rwhole.dimensions()[0] != B))
    return ffi::Error::InvalidArgument("road generation: keys (2, B), constants (3, B), delays (B), 2 or 4 tracks");
  if (gen) {
    for (int64_t b = 0; b < B; b++)
      if (rwhole.typed_data()[b] < 0 || rwhole.typed_data()[b] > road_history - 2)
        return ffi::Error::InvalidArgument("road generation: a rear delay beyond the history");
  }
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
  // the controller's constants (NCP, B) and state (NS, B)
  const int nmf = static_cast<int>(n_mf);
  int64_t NCP = 0, NS = 0;
  if (!controller_sizes(kind, nmf, &NCP, &NS))
    return ffi::Error::InvalidArgument("unknown controller kind, or PSMC not with 1 to 9 memberships per input");
  if (n_sub < 1) return ffi::Error::InvalidArgument("n_sub must be >= 1");
  const auto cd = ctl.dimensions(), sd = cst_in.dimensions();
  if (cd.size() != 2 || sd.size() != 2 || cd[0] != std::max<int64_t>(NCP, 1) || cd[1] != B ||
      sd[0] != std::max<int64_t>(NS, 1) || sd[1] != B)
    return ffi::Error::InvalidArgument("the controller's constants or state have the wrong shape for its kind");
  const int64_t start = start_buf.typed_data()[0];
  const T* Q = q.typed_data();
  const T* C = car.typed_data();
  const Chains<T> f{sos.typed_data(), chains.typed_data(), nch, static_cast<int>(quartic_chain),
                    static_cast<int>(quartic_row)};
  const T h = T(dt), h2 = T(0.5 * dt), h6 = T(dt / 6.0), E = T(eps);
  const T tl = T(travel_limit), dd = T(div_defl);
  const T fl = force_limit > 0 ? T(force_limit) : std::numeric_limits<T>::infinity();
  const T hc = T(dt * static_cast<double>(n_sub)), meps = T(model_eps);   // the control period
  const bool active = kind != PASSIVE, travel = travel_limit > 0;
  const bool ideal = flags & 1, lowpass = flags & 2, sat = flags & 4;
  const int64_t n_tiles = (B + TILE - 1) / TILE;
  const Run<T> run{f, h, h2, h6, E, tl, dd, fl, hc, meps, k0, n_sub, static_cast<int>(kind), nmf, active,
                   travel, ideal, lowpass, sat};
  // checkpoints (the adjoint's, see adjoint.h): the state at samples 0, K, 2K, ... of the call
  const int64_t NCK = NX + 4 + NA + 2 * NSEC + NS;
  if (ck_every < 0 || (ck_every > 0 && (start != 0 || !with_last || ckpt->dimensions().size() != 3 ||
                                        ckpt->dimensions()[0] != L / ck_every + 1 || ckpt->dimensions()[1] != NCK ||
                                        ckpt->dimensions()[2] != B)))
    return ffi::Error::InvalidArgument("checkpoints: (L / K + 1, NCK, B), from step 0, with the last sample");
  // a generated road with checkpoints (the gradient's forward pass): the tracks' samples (L + 1, nt, B)
  // for the adjoint's replay, which reads them like a given road (the rear wheels rebuilt by rear_height)
  const bool keep_tracks = gen && ck_every > 0;
  if (keep_tracks && (tracks->dimensions().size() != 3 || tracks->dimensions()[0] != L + 1 ||
                      tracks->dimensions()[1] != road_tracks || tracks->dimensions()[2] != B))
    return ffi::Error::InvalidArgument("tracks: (L + 1, road_tracks, B) for a generated road with checkpoints");
  T* TR = keep_tracks ? tracks->typed_data() : nullptr;

  // Tiles are independent: worker w takes tiles w, w + W, ...; each car's arithmetic is the same
  // whatever the number of workers.
  const unsigned fpmode = JAXSUSP_GET_FPMODE();       // XLA's thread: denormals flushed
  auto work = [&](int64_t first, int64_t stride) {
    JAXSUSP_SET_FPMODE(fpmode);
    Tile<T> t(NA, NSEC, NCP, NS, static_cast<int>(kind));
    T *X = t.X.data(), *A = t.A.data(), *Fl = t.Fl.data(), *P = t.P.data(), *Cp = t.Cp.data(), *S = t.S.data();
    T* U = t.U.data();
    int32_t* bad = t.bad.data();
    RoadBuf<T> rb(gen ? static_cast<int>(road_tracks) : 0, static_cast<int>(road_history));
    RoadTile<T>& road = rb.view;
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
        for (int64_t r = 0; r < NCP; r++) Cp[r * TILE + j] = ctl.typed_data()[r * B + b];
        for (int64_t r = 0; r < NS; r++) S[r * TILE + j] = cst_in.typed_data()[r * B + b];
        // the force held since the last control instant (the last sample's, in the accumulator)
        for (int i = 0; i < 4; i++) U[i * TILE + j] = active ? A[(U_PREV + i) * TILE + j] : T(0);
        bad[j] = bad_in.typed_data()[b];
        if (gen) {      // the road starts flat (ISO8608Stream.init, .first)
          rb.load(j, b, B, rkeys.typed_data(), rconst.typed_data(), rwhole.typed_data());
          for (int i = 0; i < 4; i++) t.qa[i * TILE + j] = T(0);
        } else {
          for (int i = 0; i < 4; i++) t.qa[i * TILE + j] = Q[b * sB + i * sI];
        }
      }
      t.set_uniform(NCP);
      t.forget_weight_bounds();
      if (gen) rb.flat();
      if (TR)
        for (int i = 0; i < road_tracks; i++)
          for (int j = 0; j < n; j++) TR[i * B + lo + j] = T(0);
      for (int64_t s = 0; s <= L; s++) {
        const bool last = (s == L);
        if (last && !with_last) break;
        const int64_t step = start + s;
        if (ck_every > 0 && s % ck_every == 0)
          checkpoint_io(t, ckpt->typed_data() + (s / ck_every) * NCK * B, B, lane, n, true, NA, NSEC, NS);
        if (!last) {
          if (gen) {
            road_next(road, step, t.qb.data());
            if (TR) {
              T* row = TR + (s + 1) * road_tracks * B + lo;
              for (int i = 0; i < road_tracks; i++)
                for (int j = 0; j < n; j++) row[i * B + j] = road.last[i * TILE + j];
            }
          } else {
            const T* qn = Q + (s + 1) * sT;
            for (int j = 0; j < TILE; j++)
              for (int i = 0; i < 4; i++) t.qb[i * TILE + j] = qn[lane[j] * sB + i * sI];
          }
        }
        run_sample(run, t, step, last);
        std::swap(t.qa, t.qb);
      }
      const T *Xp = t.X.data(), *Ap = t.A.data(), *Fp = t.Fl.data();
      int32_t* badp = t.bad.data();
      for (int j = 0; j < n; j++) {
        const int64_t b = lo + j;
        for (int i = 0; i < NX; i++) x_out->typed_data()[i * B + b] = Xp[i * TILE + j];
        for (int64_t r = 0; r < NA; r++) acc_out->typed_data()[r * B + b] = Ap[r * TILE + j];
        for (int64_t s = 0; s < 2 * NSEC; s++) filt_out->typed_data()[s * B + b] = Fp[s * TILE + j];
        for (int64_t r = 0; r < std::max<int64_t>(NS, 1); r++)
          cst_out->typed_data()[r * B + b] = NS ? S[r * TILE + j] : T(0);
        bad_out->typed_data()[b] = badp[j];
      }
    }
  };
  run_workers(threads, n_tiles, work);
  return ffi::Error::Success();
}

// The road noise alone (a check of the generator against jax.random in the tests): xi (length, n_tracks, B)
// float32 at samples start .. start + length - 1 of each car's key, as road.track_noise draws them.
ffi::Error RoadNoise(ffi::Buffer<ffi::U32> keys, int64_t start, int64_t n_tracks, ffi::ResultBuffer<ffi::F32> out) {
  const auto od = out->dimensions();
  if (keys.dimensions().size() != 2 || keys.dimensions()[0] != 2 || od.size() != 3 || od[1] != n_tracks ||
      od[2] != keys.dimensions()[1] || start < 0)
    return ffi::Error::InvalidArgument("road noise: keys (2, B), out (length, n_tracks, B), start >= 0");
  const int64_t B = od[2], len = od[0];
  for (int64_t b = 0; b < B; b++)
    for (int64_t t = 0; t < len; t++) {
      const int64_t m = start + t;
      uint32_t b0 = 0u, b1 = static_cast<uint32_t>(m / 128);
      JAXSUSP_THREEFRY(keys.typed_data()[b], keys.typed_data()[B + b], b0, b1);
      for (int64_t tr = 0; tr < n_tracks; tr++) {
        uint32_t x0 = 0u, x1 = static_cast<uint32_t>((m % 128) * n_tracks + tr);
        JAXSUSP_THREEFRY(b0, b1, x0, x1);
        float x, w, z;
        JAXSUSP_NORMAL_CENTRAL(x0 ^ x1, x, w, z);
        out->typed_data()[(t * n_tracks + tr) * B + b] = w >= 5.0f ? normal_tail(x, w) : z;
      }
    }
  return ffi::Error::Success();
}

#include "adjoint.h"

}  // namespace

#define JAXSUSP_BIND(DT)                                                                                  \
  ffi::Ffi::Bind()                                                                                       \
      .Arg<ffi::Buffer<DT>>()        /* q */                                                             \
      .Arg<ffi::Buffer<DT>>()        /* x */                                                             \
      .Arg<ffi::Buffer<DT>>()        /* car */                                                           \
      .Arg<ffi::Buffer<DT>>()        /* acc */                                                           \
      .Arg<ffi::Buffer<DT>>()        /* filt */                                                          \
      .Arg<ffi::Buffer<ffi::S32>>()  /* bad */                                                           \
      .Arg<ffi::Buffer<DT>>()        /* ctl */                                                           \
      .Arg<ffi::Buffer<DT>>()        /* cst */                                                           \
      .Arg<ffi::Buffer<DT>>()        /* sos */                                                           \
      .Arg<ffi::Buffer<ffi::S32>>()  /* chains */                                                        \
      .Arg<ffi::Buffer<ffi::S32>>()  /* start */                                                         \
      .Arg<ffi::Buffer<ffi::U32>>()  /* rkeys */                                                         \
      .Arg<ffi::Buffer<DT>>()        /* rconst */                                                        \
      .Arg<ffi::Buffer<ffi::S32>>()  /* rwhole */                                                        \
      .Attr<double>("dt")                                                                                \
      .Attr<double>("eps")                                                                               \
      .Attr<int64_t>("k0")                                                                               \
      .Attr<double>("travel_limit")                                                                      \
      .Attr<double>("force_limit")                                                                       \
      .Attr<double>("div_defl")                                                                          \
      .Attr<int64_t>("with_last")                                                                        \
      .Attr<int64_t>("quartic_chain")                                                                    \
      .Attr<int64_t>("quartic_row")                                                                      \
      .Attr<int64_t>("batch_first")                                                                      \
      .Attr<int64_t>("threads")                                                                          \
      .Attr<int64_t>("kind")                                                                             \
      .Attr<int64_t>("n_sub")                                                                            \
      .Attr<int64_t>("flags")                                                                            \
      .Attr<int64_t>("n_mf")                                                                             \
      .Attr<double>("model_eps")                                                                         \
      .Attr<int64_t>("road_tracks")                                                                      \
      .Attr<int64_t>("road_history")                                                                     \
      .Attr<int64_t>("road_steps")                                                                       \
      .Attr<int64_t>("ckpt_every")                                                                       \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<ffi::S32>>()                                                                      \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()        /* tracks */

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsuspRolloutF32, Rollout<ffi::F32>, JAXSUSP_BIND(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsuspRolloutF64, Rollout<ffi::F64>, JAXSUSP_BIND(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsuspRoadNoise, RoadNoise,
                              ffi::Ffi::Bind().Arg<ffi::Buffer<ffi::U32>>().Attr<int64_t>("start")
                                  .Attr<int64_t>("n_tracks").Ret<ffi::Buffer<ffi::F32>>());

#define JAXSUSP_BIND_VJP(DT)                                                                              \
  ffi::Ffi::Bind()                                                                                       \
      .Arg<ffi::Buffer<DT>>()        /* q */                                                             \
      .Arg<ffi::Buffer<DT>>()        /* car */                                                           \
      .Arg<ffi::Buffer<DT>>()        /* ctl */                                                           \
      .Arg<ffi::Buffer<DT>>()        /* sos */                                                           \
      .Arg<ffi::Buffer<ffi::S32>>()  /* chains */                                                        \
      .Arg<ffi::Buffer<DT>>()        /* ckpt */                                                          \
      .Arg<ffi::Buffer<DT>>()        /* ct_x */                                                          \
      .Arg<ffi::Buffer<DT>>()        /* ct_acc */                                                        \
      .Arg<ffi::Buffer<DT>>()        /* ct_filt */                                                       \
      .Arg<ffi::Buffer<DT>>()        /* ct_cst */                                                        \
      .Arg<ffi::Buffer<DT>>()        /* rconst */                                                        \
      .Arg<ffi::Buffer<ffi::S32>>()  /* rwhole */                                                        \
      .Attr<double>("dt")                                                                                \
      .Attr<double>("eps")                                                                               \
      .Attr<int64_t>("k0")                                                                               \
      .Attr<double>("travel_limit")                                                                      \
      .Attr<double>("force_limit")                                                                       \
      .Attr<int64_t>("quartic_chain")                                                                    \
      .Attr<int64_t>("quartic_row")                                                                      \
      .Attr<int64_t>("threads")                                                                          \
      .Attr<int64_t>("kind")                                                                             \
      .Attr<int64_t>("n_sub")                                                                            \
      .Attr<int64_t>("flags")                                                                            \
      .Attr<int64_t>("n_mf")                                                                             \
      .Attr<double>("model_eps")                                                                         \
      .Attr<int64_t>("ckpt_every")                                                                       \
      .Attr<int64_t>("road_tracks")                                                                      \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()                                                                            \
      .Ret<ffi::Buffer<DT>>()

#define JAXSUSP_BIND_ROAD(DT)                                                                             \
  ffi::Ffi::Bind()                                                                                       \
      .Arg<ffi::Buffer<ffi::U32>>()                                                                      \
      .Arg<ffi::Buffer<DT>>()                                                                            \
      .Arg<ffi::Buffer<ffi::S32>>()                                                                      \
      .Attr<int64_t>("road_tracks")                                                                      \
      .Attr<int64_t>("road_history")                                                                     \
      .Attr<int64_t>("threads")                                                                          \
      .Ret<ffi::Buffer<DT>>()

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsuspRolloutVjpF32, RolloutVjp<ffi::F32>, JAXSUSP_BIND_VJP(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsuspRolloutVjpF64, RolloutVjp<ffi::F64>, JAXSUSP_BIND_VJP(ffi::F64));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsuspRoadSamplesF32, RoadSamples<ffi::F32>, JAXSUSP_BIND_ROAD(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxsuspRoadSamplesF64, RoadSamples<ffi::F64>, JAXSUSP_BIND_ROAD(ffi::F64));
