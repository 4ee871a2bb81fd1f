/* A fused RK4 kernel of the passive full car, for bench_fused.py: what a hand-written native kernel reaches.

   The same equations, RK4 and road convention as peers.py's numba kernel (q sampled every dt, linearly
   interpolated inside the step; the sum of the squared heave acceleration at the T sample times), but laid out
   as XLA's fast path is: batch last, q (T, 4, B), and the cars of a tile of TILE in the SIMD lanes of one
   `omp simd` loop, so that a car's 14 states stay in registers through the four RK4 stages. OpenMP threads
   take whole tiles. IEEE arithmetic: built with -O3 -march=native -fopenmp -fno-math-errno (sqrt then
   vectorises; no -ffast-math), so only GCC's default contraction of a*b+c into FMA separates it from numba. */
#include <math.h>
#include <string.h>
#define TILE 64
#define DERIV(T, X, Q0,Q1,Q2,Q3, K) do { \
  T zf = X[0] - a*X[1], zr = X[0] + b*X[1], vf = X[7] - a*X[8], vr = X[7] + b*X[8], hp = h*X[2], hv = h*X[9]; \
  T d1 = zf + hp - X[3], d2 = zf - hp - X[4], d3 = zr + hp - X[5], d4 = zr - hp - X[6]; \
  T v1 = vf + hv - X[10], v2 = vf - hv - X[11], v3 = vr + hv - X[12], v4 = vr - hv - X[13]; \
  T F1 = ks*d1 + kn*d1*d1*d1 + c1*v1 + c2*FABS(v1) + c3*COPYSIGN(SQRT(FABS(v1)), v1); \
  T F2 = ks*d2 + kn*d2*d2*d2 + c1*v2 + c2*FABS(v2) + c3*COPYSIGN(SQRT(FABS(v2)), v2); \
  T F3 = ks*d3 + kn*d3*d3*d3 + c1*v3 + c2*FABS(v3) + c3*COPYSIGN(SQRT(FABS(v3)), v3); \
  T F4 = ks*d4 + kn*d4*d4*d4 + c1*v4 + c2*FABS(v4) + c3*COPYSIGN(SQRT(FABS(v4)), v4); \
  K[0] = X[7]; K[1] = X[8]; K[2] = X[9]; K[3] = X[10]; K[4] = X[11]; K[5] = X[12]; K[6] = X[13]; \
  K[7] = -(F1 + F2 + F3 + F4)*inv_m; K[8] = (a*(F1 + F2) - b*(F3 + F4))*inv_jy; K[9] = h*(-F1 + F2 - F3 + F4)*inv_jx; \
  K[10] = (F1 - kt*(X[3] - Q0))*inv_mu; K[11] = (F2 - kt*(X[4] - Q1))*inv_mu; \
  K[12] = (F3 - kt*(X[5] - Q2))*inv_mu; K[13] = (F4 - kt*(X[6] - Q3))*inv_mu; } while (0)

/* B must be a multiple of TILE (the caller checks). */
#define KERNEL(NAME, T) \
void NAME(const T *restrict q, int n_t, int B, const T *restrict c, T dt, T *restrict sumsq, T *restrict xf) { \
  const T ks=c[0], kn=c[1], kt=c[2], c1=c[3], c2=c[4], c3=c[5], h=c[6], a=c[7], b=c[8], inv_m=c[9], inv_jy=c[10], inv_jx=c[11], inv_mu=c[12]; \
  const T h2 = dt/2, h6 = dt/6, half = (T)0.5; \
  int ntile = B / TILE; \
  _Pragma("omp parallel for schedule(static)") \
  for (int it = 0; it < ntile; it++) { \
    int lo = it*TILE; \
    T Xs[14][TILE]; T acc[TILE]; memset(Xs, 0, sizeof Xs); memset(acc, 0, sizeof acc); \
    for (int k = 0; k < n_t - 1; k++) { \
      const T *qa = q + (size_t)k*4*B + lo, *qb = q + (size_t)(k+1)*4*B + lo; \
      _Pragma("omp simd") \
      for (int j = 0; j < TILE; j++) { \
        T x[14], y[14], k1[14], k2[14], k3[14], k4[14]; \
        for (int i = 0; i < 14; i++) x[i] = Xs[i][j]; \
        T a0 = qa[j], a1 = qa[B+j], a2 = qa[2*B+j], a3 = qa[3*B+j]; \
        T b0 = qb[j], b1 = qb[B+j], b2 = qb[2*B+j], b3 = qb[3*B+j]; \
        T m0 = half*(a0+b0), m1 = half*(a1+b1), m2 = half*(a2+b2), m3 = half*(a3+b3); \
        DERIV(T, x, a0,a1,a2,a3, k1); acc[j] += k1[7]*k1[7]; \
        for (int i = 0; i < 14; i++) y[i] = x[i] + h2*k1[i]; \
        DERIV(T, y, m0,m1,m2,m3, k2); \
        for (int i = 0; i < 14; i++) y[i] = x[i] + h2*k2[i]; \
        DERIV(T, y, m0,m1,m2,m3, k3); \
        for (int i = 0; i < 14; i++) y[i] = x[i] + dt*k3[i]; \
        DERIV(T, y, b0,b1,b2,b3, k4); \
        for (int i = 0; i < 14; i++) Xs[i][j] = x[i] + h6*(k1[i] + (k2[i] + k2[i]) + (k3[i] + k3[i]) + k4[i]); \
      } \
    } \
    const T *ql = q + (size_t)(n_t-1)*4*B + lo; \
    for (int j = 0; j < TILE; j++) { \
      T x[14], kl[14]; for (int i = 0; i < 14; i++) x[i] = Xs[i][j]; \
      DERIV(T, x, ql[j], ql[B+j], ql[2*B+j], ql[3*B+j], kl); \
      sumsq[lo+j] = acc[j] + kl[7]*kl[7]; \
      for (int i = 0; i < 14; i++) xf[(size_t)i*B + lo + j] = x[i]; \
    } \
  } \
}
#define FABS fabsf
#define SQRT sqrtf
#define COPYSIGN copysignf
KERNEL(rk4_f32, float)
#undef FABS
#undef SQRT
#undef COPYSIGN
#define FABS fabs
#define SQRT sqrt
#define COPYSIGN copysign
KERNEL(rk4_f64, double)

/* The machine's fused multiply-add peak as native code reaches it: every thread runs NACC independent
   chains y = y*a + b in the SIMD lanes (GCC contracts them into FMA instructions under -march=native),
   2 flops each per iteration; NACC fills 16 AVX2 registers (512 bytes), enough chains to hide the FMA
   latency on two ports. Returns the sum of the chains (so the loop is not removed). */
#define PEAK(NAME, T) \
double NAME(long iters) { \
  double total = 0.0; \
  _Pragma("omp parallel reduction(+:total)") \
  { \
    enum { NACC = 512 / sizeof(T) }; \
    T y[NACC]; const T a = (T)0.999999, b = (T)1e-7; \
    for (int j = 0; j < NACC; j++) y[j] = (T)j; \
    for (long it = 0; it < iters; it++) { \
      _Pragma("omp simd") \
      for (int j = 0; j < NACC; j++) y[j] = y[j]*a + b; \
    } \
    for (int j = 0; j < NACC; j++) total += (double)y[j]; \
  } \
  return total; \
}
PEAK(fma_peak_f32, float)
PEAK(fma_peak_f64, double)
