// The reverse-mode derivative (adjoint) of the rollout kernel of rollout.cc, for the passive car and the
// Skyhook, LQR and PSMC controllers: given the cotangents of the kernel's outputs (the final state, the
// accumulators, the filters' registers, the controller's state), the cotangents of its inputs (the
// initial state and accumulators, the car's and the controller's constant rows). XLA differentiates
// everything around the kernel (the rows from the parameters, the metrics from the accumulators).
//
// How: the forward call stores a checkpoint of a tile's state every K samples (rollout.cc,
// checkpoint_io). The adjoint walks the segments backwards: it restores a segment's checkpoint, replays
// the segment with run_sample (the same code, so the same bits) recording each sample's inputs, then
// runs the samples' adjoints in reverse. Each sample's adjoint recomputes the RK4 stages from the
// recorded state and propagates the cotangents through the filters, the statistics, the step and the
// control law, in the reverse of run_sample's order. The derivative conventions are JAX's: d|x|/dx = 1
// at x = 0, a clip passes the cotangent inside its bounds, a running peak passes it to the sample that
// set it (ties, which JAX splits, occur only in the warm-up, where the sample's weight is 0).
//
// Included by rollout.cc inside its namespace, after the forward code.

// Car rows with a derivative: ks kn kt c1 c2 c3 h a b 1/m 1/Jy 1/Jx 1/mu (rows 0 .. 12), then the anti-roll
// bars' k_af / l^2, k_ar / l^2 (rows CAR_ARB, CAR_ARB + 1; the static wheel loads between them only count
// tyre lifts, which are not differentiable). lp[] and LP hold them in this order, NPD rows.
constexpr int NPD = 15, NPD_FIRST = 13;

// The cotangents of the derivative's inputs (state X, forces UU; car constants into the lane's lp[])
// from the cotangent LK of dX/dt, and LDX / LVX of the deflections D and rates V it also returns,
// accumulated into LXO, LUO (if ACTIVE) and lp. The forward's values recomputed from X. The anti-roll
// bars (JAXSUSP_DERIV: F_1 += fa, F_2 -= fa, fa = kaf (D_1 - D_2), the same at the rear) pass
// LF_1 - LF_2 to fa: to kaf's lp[13] times D_1 - D_2, and to D_1 and D_2 times +-kaf.
#define JAXSUSP_DERIV_ADJ(X, QQ, UU, LK, LDX, LVX, LXO, LUO)                                           \
  do {                                                                                                   \
    const T zf = X[0] - a * X[1], zr = X[0] + b * X[1], hp = h * X[2];                                   \
    const T vf = X[7] - a * X[8], vr = X[7] + b * X[8], hv = h * X[9];                                   \
    T D_[4], V_[4], F_[4], Ld_[4], Lv_[4], LF_[4];                                                       \
    D_[0] = zf + hp - X[3]; D_[1] = zf - hp - X[4]; D_[2] = zr + hp - X[5]; D_[3] = zr - hp - X[6];      \
    V_[0] = vf + hv - X[10]; V_[1] = vf - hv - X[11]; V_[2] = vr + hv - X[12]; V_[3] = vr - hv - X[13];  \
    T rs_[4];                                                                                            \
    _Pragma("GCC unroll 4") for (int i_ = 0; i_ < 4; i_++) {                                             \
      const T di = D_[i_], vi = V_[i_], av = std::fabs(vi);                                              \
      rs_[i_] = T(1) / std::sqrt(av + E);      /* one division: the damper's terms and their slope */   \
      F_[i_] = ks * di + kn * (di * di * di) + c1 * vi + c2 * av + c3 * (vi * rs_[i_]);                  \
      if (active) F_[i_] = F_[i_] - UU[i_];                                                              \
    }                                                                                                    \
    const T fa_ = kaf * (D_[0] - D_[1]), ra_ = kar * (D_[2] - D_[3]);                                    \
    F_[0] = F_[0] + fa_; F_[1] = F_[1] - fa_; F_[2] = F_[2] + ra_; F_[3] = F_[3] - ra_;                  \
    const T fF_ = F_[0] + F_[1], rF_ = F_[2] + F_[3], rl_ = -F_[0] + F_[1] - F_[2] + F_[3];              \
    lp[9] += -(F_[0] + F_[1] + F_[2] + F_[3]) * LK[7];                                                   \
    lp[10] += (a * fF_ - b * rF_) * LK[8];                                                               \
    lp[7] += fF_ * ijy * LK[8];                                                                          \
    lp[8] -= rF_ * ijy * LK[8];                                                                          \
    lp[6] += rl_ * ijx * LK[9];                                                                          \
    lp[11] += h * rl_ * LK[9];                                                                           \
    _Pragma("GCC unroll 7") for (int i_ = 0; i_ < 7; i_++) LXO[7 + i_] += LK[i_];                        \
    _Pragma("GCC unroll 4") for (int i_ = 0; i_ < 4; i_++) {                                             \
      const T zt_ = X[3 + i_] - QQ[i_];                                                                  \
      const T LF = -im * LK[7] + (i_ < 2 ? a : -b) * ijy * LK[8] + ((i_ & 1) ? h : -h) * ijx * LK[9] +   \
                   imu * LK[10 + i_];                                                                    \
      LF_[i_] = LF;                                                                                      \
      LXO[3 + i_] -= kt * imu * LK[10 + i_];                                                             \
      lp[2] -= zt_ * imu * LK[10 + i_];                                                                  \
      lp[12] += (F_[i_] - kt * zt_) * LK[10 + i_];                                                       \
      if (active) LUO[i_] -= LF;                                                                         \
      const T di = D_[i_], vi = V_[i_], av = std::fabs(vi), r_ = rs_[i_];                                \
      const T sg = vi >= T(0) ? T(1) : T(-1);                                                            \
      lp[0] += di * LF;                                                                                  \
      lp[1] += (di * di * di) * LF;                                                                      \
      lp[3] += vi * LF;                                                                                  \
      lp[4] += av * LF;                                                                                  \
      lp[5] += (vi * r_) * LF;                                                                           \
      Ld_[i_] = LF * (ks + T(3) * kn * (di * di)) + LDX[i_];                                             \
      Lv_[i_] = LF * (c1 + c2 * sg + c3 * ((T(0.5) * av + E) * (r_ * r_ * r_))) + LVX[i_];               \
    }                                                                                                    \
    {                                                                                                    \
      const T Lfa_ = LF_[0] - LF_[1], Lra_ = LF_[2] - LF_[3];                                            \
      lp[13] += (D_[0] - D_[1]) * Lfa_;                                                                  \
      lp[14] += (D_[2] - D_[3]) * Lra_;                                                                  \
      Ld_[0] += kaf * Lfa_; Ld_[1] -= kaf * Lfa_; Ld_[2] += kar * Lra_; Ld_[3] -= kar * Lra_;            \
    }                                                                                                    \
    const T Lzf = Ld_[0] + Ld_[1], Lzr = Ld_[2] + Ld_[3], Lhp = Ld_[0] - Ld_[1] + Ld_[2] - Ld_[3];       \
    LXO[0] += Lzf + Lzr; LXO[1] += -a * Lzf + b * Lzr; LXO[2] += h * Lhp;                                \
    lp[7] -= X[1] * Lzf; lp[8] += X[1] * Lzr; lp[6] += X[2] * Lhp;                                       \
    _Pragma("GCC unroll 4") for (int i_ = 0; i_ < 4; i_++) LXO[3 + i_] -= Ld_[i_];                       \
    const T Lvf = Lv_[0] + Lv_[1], Lvr = Lv_[2] + Lv_[3], Lhv = Lv_[0] - Lv_[1] + Lv_[2] - Lv_[3];       \
    LXO[7] += Lvf + Lvr; LXO[8] += -a * Lvf + b * Lvr; LXO[9] += h * Lhv;                                \
    lp[7] -= X[8] * Lvf; lp[8] += X[8] * Lvr; lp[6] += X[9] * Lhv;                                       \
    _Pragma("GCC unroll 4") for (int i_ = 0; i_ < 4; i_++) LXO[10 + i_] -= Lv_[i_];                      \
  } while (0)

// What the adjoint records of each sample of a segment (rows of TILE): the state and the force used,
// the road at the sample and the next, the peaks and the last forces before the sample's statistics,
// the chains' outputs, and the controller's state before its update.
constexpr int R_X = 0, R_U = 14, R_QA = 18, R_QB = 22, R_PK = 26, R_UP = 38, R_Y = 42;
// the peak rows in R_PK order
constexpr int PEAK_ROWS[12] = {PK, PK + 1, PK + 2, D_PK, D_PK + 1, D_PK + 2, D_PK + 3,
                               ZT_PK, ZT_PK + 1, ZT_PK + 2, ZT_PK + 3, U_PK};

template <typename T>
static inline T sgn_abs(T x) { return x >= T(0) ? T(1) : T(-1); }    // d|x|/dx, JAX's at 0

// The filters' adjoint of one sample: the cotangents of the registers LFl (in: after the sample, out:
// before it) and of the accumulator rows LA give the cotangents of the body accelerations La3 (set).
template <typename T>
static void filter_adj(const T* LA, T* LFl, T* La3, const T* Y, bool on, const Chains<T>& f) {
  const T w = on ? T(1) : T(0);
  alignas(64) T ly[TILE];
  for (int i = 0; i < 3 * TILE; i++) La3[i] = T(0);
  for (int c = f.nch - 1; c >= 0; c--) {
    const T* y = Y + c * TILE;
    const T* lsq = LA + f.ch[4 * c + 3] * TILE;
    const bool q4 = c == f.quartic_chain;
    const T* l4 = LA + f.quartic_row * TILE;
#pragma omp simd
    for (int j = 0; j < TILE; j++) {
      const T yj = y[j];
      T l = T(2) * w * yj * lsq[j];
      if (q4) l += T(4) * w * (yj * yj) * yj * l4[j];
      ly[j] = l;
    }
    for (int s = f.ch[4 * c + 2] - 1; s >= f.ch[4 * c + 1]; s--) {
      const T b0 = f.sos[5 * s], b1 = f.sos[5 * s + 1], b2 = f.sos[5 * s + 2], a1 = f.sos[5 * s + 3],
              a2 = f.sos[5 * s + 4];
      T* r0 = LFl + (2 * s) * TILE;
      T* r1 = r0 + TILE;
#pragma omp simd
      for (int j = 0; j < TILE; j++) {
        const T l0 = r0[j], l1 = r1[j];
        const T lout = ly[j] - a1 * l0 - a2 * l1;
        ly[j] = b0 * lout + b1 * l0 + b2 * l1;
        r0[j] = lout;
        r1[j] = l0;
      }
    }
    T* la = La3 + f.ch[4 * c] * TILE;
#pragma omp simd
    for (int j = 0; j < TILE; j++) la[j] += ly[j];
  }
}

// The adjoint of one sample's statistics and (if `advance`) RK4 step, for a tile: LX in: the cotangent of
// the state after the step (of the state itself at the last sample), out: of the state at the sample; LA
// the accumulators' cotangents (peaks and last forces updated); LU (+=) the held force's; LP (+=) the
// car rows'. rec: the sample's record; La3 the filters' cotangents of the body accelerations.
template <typename T, bool advance, bool active>
static void sample_adj(const T* __restrict P, const T* __restrict rec, const T* __restrict La3, T* __restrict LX,
                       T* __restrict LA, T* __restrict LU, T* __restrict LP, int64_t step, bool on, T E, T dt, T h2,
                       T h6, T tl, T fl) {
  const T w = on ? T(1) : T(0);
  const T wr = (on && step >= 1) ? T(1) : T(0);
  const T half = T(0.5), two = T(2);
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    const T ks = P[0 * TILE + j], kn = P[1 * TILE + j], kt = P[2 * TILE + j], c1 = P[3 * TILE + j],
            c2 = P[4 * TILE + j], c3 = P[5 * TILE + j], h = P[6 * TILE + j], a = P[7 * TILE + j],
            b = P[8 * TILE + j], im = P[9 * TILE + j], ijy = P[10 * TILE + j], ijx = P[11 * TILE + j],
            imu = P[12 * TILE + j], kaf = P[CAR_ARB * TILE + j], kar = P[(CAR_ARB + 1) * TILE + j];
    T x[NX], u[4], q0[4], q1[4], qm[4], k1[NX], d[4], v[4];
    T lp[NPD], Lx[NX], Lk1[NX], Ld[4], Lv[4], Lu[4];
#pragma GCC unroll 16
    for (int i = 0; i < NX; i++) x[i] = rec[(R_X + i) * TILE + j];
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) {
      u[i] = active ? rec[(R_U + i) * TILE + j] : T(0);
      q0[i] = rec[(R_QA + i) * TILE + j];
      q1[i] = rec[(R_QB + i) * TILE + j];
      qm[i] = half * (q0[i] + q1[i]);
      Lu[i] = T(0);
      Ld[i] = T(0);
      Lv[i] = T(0);
    }
#pragma GCC unroll 15
    for (int i = 0; i < NPD; i++) lp[i] = T(0);
    JAXSUSP_DERIV(x, q0, u, k1, d, v);
    // ---- the statistics (tile_stats) ----
#pragma GCC unroll 16
    for (int i = 0; i < NX; i++) Lk1[i] = T(0);
#pragma GCC unroll 3
    for (int i = 0; i < 3; i++) {
      const T acc = k1[7 + i];
      T l = La3[i * TILE + j] + two * w * acc * LA[(SQ + i) * TILE + j];
      const T pk = rec[(R_PK + i) * TILE + j];
      if (!(pk > w * std::fabs(acc))) {
        l += w * sgn_abs(acc) * LA[(PK + i) * TILE + j];
        LA[(PK + i) * TILE + j] = T(0);
      }
      Lk1[7 + i] = l;
    }
    T Lzt[4];
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) {
      const T di = d[i], zt = x[3 + i] - q0[i];
      T l = two * w * di * LA[(D_SQ + i) * TILE + j];
      const T pd = rec[(R_PK + 3 + i) * TILE + j];
      if (!(pd > w * std::fabs(di))) {
        l += w * sgn_abs(di) * LA[(D_PK + i) * TILE + j];
        LA[(D_PK + i) * TILE + j] = T(0);
      }
      // the travel excess (tl = inf without a limit: no excess; one instance for both)
      const T ex = maxv(std::fabs(di) - tl, T(0));
      l += two * w * ex * sgn_abs(di) * LA[(TRAVEL + i) * TILE + j];
      Ld[i] = l;
      T lz = two * w * zt * LA[(ZT_SQ + i) * TILE + j];
      const T pz = rec[(R_PK + 7 + i) * TILE + j];
      if (!(pz > w * std::fabs(zt))) {
        lz += w * sgn_abs(zt) * LA[(ZT_PK + i) * TILE + j];
        LA[(ZT_PK + i) * TILE + j] = T(0);
      }
      Lzt[i] = lz;
    }
    if (active) {
      // upk: max over the corners of |u|, the later corner on a tie (tile_stats' order)
      T upk = T(0), arg = T(0);
#pragma GCC unroll 4
      for (int i = 0; i < 4; i++) {
        const T au = std::fabs(u[i]);
        const bool take = i == 0 || !(upk > au);
        upk = take ? au : upk;
        arg = take ? T(i) : arg;
      }
      const T lsq = LA[U_SQ * TILE + j], ldu = LA[DU_SQ * TILE + j], lpw = LA[PWR * TILE + j],
              lfx = LA[FORCE_EX * TILE + j];
      const bool newpk = !(rec[(R_PK + 11) * TILE + j] > w * upk);   // this sample set the peak
      const T lupk = newpk ? w * LA[U_PK * TILE + j] : T(0);
      LA[U_PK * TILE + j] = newpk ? T(0) : LA[U_PK * TILE + j];
#pragma GCC unroll 4
      for (int i = 0; i < 4; i++) {
        const T ui = u[i], du = ui - rec[(R_UP + i) * TILE + j];
        const T ldui = two * wr * du * ldu;
        T l = two * w * ui * lsq + ldui + LA[(U_PREV + i) * TILE + j];
        LA[(U_PREV + i) * TILE + j] = -ldui;
        l += arg == T(i) ? sgn_abs(ui) * lupk : T(0);
        const bool pos = ui * v[i] > T(0);                          // positive power
        l += pos ? w * v[i] * lpw : T(0);
        Lv[i] += pos ? w * ui * lpw : T(0);
        const T ex = maxv(std::fabs(ui) - fl, T(0));
        l += two * w * ex * sgn_abs(ui) * lfx;
        Lu[i] = l;
      }
    }
    // ---- the RK4 step (tile_sample), stages recomputed ----
    T y2[NX], y3[NX], y4[NX], k2[NX], k3[NX], dd_[4], vv_[4], L[NX], Lk2[NX], Lk3[NX], Lk4[NX], Ly[NX];
    T zero4[4];
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) zero4[i] = T(0);
    if (advance) {
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) y2[i] = x[i] + h2 * k1[i];
      JAXSUSP_DERIV(y2, qm, u, k2, dd_, vv_);
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) y3[i] = x[i] + h2 * k2[i];
      JAXSUSP_DERIV(y3, qm, u, k3, dd_, vv_);
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) y4[i] = x[i] + dt * k3[i];
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) {
        L[i] = LX[i * TILE + j];
        Lx[i] = L[i];
        Lk4[i] = h6 * L[i];
        Lk3[i] = two * h6 * L[i];
        Lk2[i] = two * h6 * L[i];
        Lk1[i] += h6 * L[i];
        Ly[i] = T(0);
      }
      JAXSUSP_DERIV_ADJ(y4, q1, u, Lk4, zero4, zero4, Ly, Lu);
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) { Lx[i] += Ly[i]; Lk3[i] += dt * Ly[i]; Ly[i] = T(0); }
      JAXSUSP_DERIV_ADJ(y3, qm, u, Lk3, zero4, zero4, Ly, Lu);
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) { Lx[i] += Ly[i]; Lk2[i] += h2 * Ly[i]; Ly[i] = T(0); }
      JAXSUSP_DERIV_ADJ(y2, qm, u, Lk2, zero4, zero4, Ly, Lu);
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) { Lx[i] += Ly[i]; Lk1[i] += h2 * Ly[i]; }
    } else {
#pragma GCC unroll 16
      for (int i = 0; i < NX; i++) Lx[i] = LX[i * TILE + j];
    }
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) Lx[3 + i] += Lzt[i];
    JAXSUSP_DERIV_ADJ(x, q0, u, Lk1, Ld, Lv, Lx, Lu);
#pragma GCC unroll 16
    for (int i = 0; i < NX; i++) LX[i * TILE + j] = Lx[i];
    if (active) {
#pragma GCC unroll 4
      for (int i = 0; i < 4; i++) LU[i * TILE + j] += Lu[i];
    }
#pragma GCC unroll 15
    for (int i = 0; i < NPD; i++) LP[i * TILE + j] += lp[i];
  }
}

// ---- the control laws' adjoints at a control instant: LU (the held force's cotangent) into LX, the
// constants' LC and (PSMC) the state's LS (in: after the update, out: before it). With `uni` the constants
// are read from lane 0 (as the laws read them: JAXSUSP_CJ); their cotangents LC stay per lane ----

template <typename T, bool ideal, bool uni>
static void skyhook_adj(const T* __restrict Cp, const T* __restrict X, const T* __restrict LU, T* __restrict LX,
                        T* __restrict LC) {
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    const T vb[3] = {X[7 * TILE + j], X[8 * TILE + j], X[9 * TILE + j]};
    const T csky = Cp[SK_CSKY * TILE + JAXSUSP_CJ], c1 = Cp[SK_C1 * TILE + JAXSUSP_CJ],
            umax = Cp[SK_UMAX * TILE + JAXSUSP_CJ];
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) {
      T dz = T(0);
#pragma GCC unroll 3
      for (int k = 0; k < 3; k++) dz += Cp[(SK_P + 3 * i + k) * TILE + JAXSUSP_CJ] * vb[k];
      const T dzu = X[(10 + i) * TILE + j];
      const T u = ideal ? -csky * dz + c1 * (dz - dzu) : -csky * dz;
      const T l = LU[i * TILE + j];
      const bool hi = u > umax, lo = u < -umax;
      const T lu = (hi || lo) ? T(0) : l;
      LC[SK_UMAX * TILE + j] += hi ? l : (lo ? -l : T(0));
      const T ldz = (ideal ? c1 - csky : -csky) * lu;
      LC[SK_CSKY * TILE + j] -= dz * lu;
      if (ideal) {
        LC[SK_C1 * TILE + j] += (dz - dzu) * lu;
        LX[(10 + i) * TILE + j] -= c1 * lu;
      }
#pragma GCC unroll 3
      for (int k = 0; k < 3; k++) {
        LC[(SK_P + 3 * i + k) * TILE + j] += vb[k] * ldz;
        LX[(7 + k) * TILE + j] += Cp[(SK_P + 3 * i + k) * TILE + JAXSUSP_CJ] * ldz;
      }
    }
  }
}

template <typename T, bool uni>
static void lqr_adj(const T* __restrict Cp, const T* __restrict X, const T* __restrict Q0, const T* __restrict LU,
                    T* __restrict LX, T* __restrict LC) {
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    const T umax = Cp[LQ_UMAX * TILE + JAXSUSP_CJ];
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) {
      T s = T(0);
#pragma GCC unroll 18
      for (int k = 0; k < 18; k++)
        s += Cp[(LQ_K + 18 * i + k) * TILE + JAXSUSP_CJ] * (k < 14 ? X[k * TILE + j] : Q0[(k - 14) * TILE + j]);
      const T u = -s, l = LU[i * TILE + j];
      const bool hi = u > umax, lo = u < -umax;
      const T lu = (hi || lo) ? T(0) : l;
      LC[LQ_UMAX * TILE + j] += hi ? l : (lo ? -l : T(0));
#pragma GCC unroll 18
      for (int k = 0; k < 18; k++) {
        const T z = k < 14 ? X[k * TILE + j] : Q0[(k - 14) * TILE + j];
        LC[(LQ_K + 18 * i + k) * TILE + j] -= z * lu;
        if (k < 14) LX[k * TILE + j] -= Cp[(LQ_K + 18 * i + k) * TILE + JAXSUSP_CJ] * lu;
      }
    }
  }
}

// PSMC (psmc_update, psmc_fuzzy): the forward values recomputed from the recorded state S0 and X, then
// the cotangents in reverse, with what the replay recorded of the fuzzy system (the memberships M, then D
// and the weights' squared norms: RolloutVjp's record). Loops over outputs, memberships
// and rules with the lanes innermost (as psmc_fuzzy), the intermediate values in the scratch rows Z
// (A_N rows of TILE).
constexpr int A_E = 0, A_DE = 3, A_IE = 6, A_SIG = 9, A_SV = 12, A_SW = 15, A_YW = 18, A_DM = 21, A_VM = 25,
              A_F = 29, A_LD = 33, A_LF = 36, A_SD = 40, A_SC = 43, A_G3 = 44, A_SMU = 45, A_SDOT = 46, A_LXI = 47,
              A_ACC = 49, A_LM = 50, A_AI = A_LM + 2 * MAX_MF, A_SQ = A_AI + 1, A_VSQ = A_SQ + 4, A_N = A_VSQ + 4;

// lowpass and sat are template parameters, as in psmc_update: a run-time flag inside a lane loop leaves
// loads and stores under a condition, which GCC does not if-convert, and the loop stays scalar.
template <typename T, bool lowpass, bool sat, bool uni>
static void psmc_adj(const T* __restrict Cp, const T* __restrict S0, const T* __restrict X, const T* __restrict LU,
                     T* __restrict LX, T* __restrict LS, T* __restrict LC, T* __restrict Z, const T* __restrict M,
                     int n, T hc, T meps) {
  const int nr = n * n, CEN = PS_CEN, WID = PS_CEN + 6 * n;
#define C(r) Cp[(r) * TILE + JAXSUSP_CJ]
#define ZR(r) Z[(r) * TILE + j]
  // ---- forward: the sliding variables, the reference's input and the nominal model ----
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
#pragma GCC unroll 3
    for (int o = 0; o < 3; o++) {
      T s = T(0);
      if (lowpass) {
#pragma GCC unroll 4
        for (int i = 0; i < 4; i++) s += C(PS_PINV + 4 * o + i) * X[(3 + i) * TILE + j];
      }
      ZR(A_YW + o) = s;
    }
    T F[4];
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) {
      T d = T(0), v = T(0);
#pragma GCC unroll 3
      for (int k = 0; k < 3; k++) {
        d += C(PS_PM + 3 * i + k) * X[k * TILE + j];
        v += C(PS_PM + 3 * i + k) * X[(7 + k) * TILE + j];
      }
      d = d - X[(3 + i) * TILE + j];
      v = v - X[(10 + i) * TILE + j];
      ZR(A_DM + i) = d;
      ZR(A_VM + i) = v;
      const T av = std::fabs(v), sq = std::sqrt(av + meps), vsq = v / sq;
      F[i] = C(PS_KS) * d + C(PS_KN) * (d * d * d) + C(PS_C1) * v + C(PS_C2) * av + C(PS_C3) * vsq;
      ZR(A_SQ + i) = sq;       // for the reverse below
      ZR(A_VSQ + i) = vsq;
      ZR(A_LF + i) = T(0);
    }
    // the model's anti-roll bars (psmc_update)
    const T fa = C(PS_ARBF) * (ZR(A_DM) - ZR(A_DM + 1)), ra = C(PS_ARBR) * (ZR(A_DM + 2) - ZR(A_DM + 3));
    F[0] = F[0] + fa; F[1] = F[1] - fa; F[2] = F[2] + ra; F[3] = F[3] - ra;
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) ZR(A_F + i) = F[i];
    // (the law's bracket itself is not needed: D, which contains it, was recorded)
#pragma GCC unroll 3
    for (int o = 0; o < 3; o++) {
      const T e = X[o * TILE + j] - S0[(PSS_YR + o) * TILE + j], de = X[(7 + o) * TILE + j] - S0[(PSS_DYR + o) * TILE + j];
      const T ie = S0[(PSS_INT + o) * TILE + j] + hc * e;
      const T sig = de + C(PS_K1 + o) * e + C(PS_K0 + o) * ie;
      const T sv = sig * C(PS_IEPS + o);
      ZR(A_E + o) = e;
      ZR(A_DE + o) = de;
      ZR(A_IE + o) = ie;
      ZR(A_SIG + o) = sig;
      ZR(A_SV + o) = sv;
      ZR(A_SW + o) = sat ? clipv(sv, T(1)) : (sv > T(0) ? T(1) : (sv < T(0) ? T(-1) : sv * T(0)));
    }
  }
  // ---- forward: what the replay recorded after the memberships M (6 n rows: output o's e then de): D =
  // base + D_hat + eta sw (3 rows) and the squared norms of the updated weights (3 rows). Only where a
  // lane's weights were projected (rare: ||w|| > M0) the reverse needs <Lw', w + lambda mu sigma> ----
  const T* Dr = M + 6 * n * TILE;
  const T* N2 = M + (6 * n + 3) * TILE;
  bool projected[3];
  for (int o = 0; o < 3; o++) {
    const T* nn = N2 + o * TILE;
    T* dot = Z + (A_SD + o) * TILE;
    int any = 0;
#pragma omp simd reduction(| : any)
    for (int j = 0; j < TILE; j++) {
      any |= int(nn[j] > C(PS_M0) * C(PS_M0));
      dot[j] = T(0);
    }
    projected[o] = any != 0;
    if (!any) continue;
    const T* me = M + (2 * o) * n * TILE;
    const T* mde = M + (2 * o + 1) * n * TILE;
    const T* w = S0 + (PSS_W + o * nr) * TILE;
    const T* Lw = LS + (PSS_W + o * nr) * TILE;
    for (int i = 0; i < n; i++)
      for (int k = 0; k < n; k++) {
        const int r = i * n + k;
#pragma omp simd
        for (int j = 0; j < TILE; j++) {   // w + lambda mu sigma with the forward's rounding (psmc_fuzzy)
          const T wt = w[r * TILE + j] + (((hc * C(PS_RATE)) * ZR(A_SIG + o)) * me[i * TILE + j]) * mde[k * TILE + j];
          dot[j] += Lw[r * TILE + j] * wt;
        }
      }
  }
  // ---- reverse: the law U_i = clip(-sum_o K_io D_o + c_g dzu_i, u_max) ----
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    const T gh = C(PS_GH), umax = C(PS_UMAX);
    T LD[3] = {T(0), T(0), T(0)};
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) {
      T ku = T(0);
#pragma GCC unroll 3
      for (int o = 0; o < 3; o++) ku += C(PS_K + 3 * i + o) * Dr[o * TILE + j];
      const T dzu = X[(10 + i) * TILE + j];
      const T u = -ku + gh * dzu, l = LU[i * TILE + j];
      const bool hi = u > umax, lo = u < -umax;
      const T lu = (hi || lo) ? T(0) : l;
      LC[PS_UMAX * TILE + j] += hi ? l : (lo ? -l : T(0));
      LC[PS_GH * TILE + j] += dzu * lu;
      LX[(10 + i) * TILE + j] += gh * lu;
#pragma GCC unroll 3
      for (int o = 0; o < 3; o++) {
        LC[(PS_K + 3 * i + o) * TILE + j] -= Dr[o * TILE + j] * lu;
        LD[o] -= C(PS_K + 3 * i + o) * lu;
      }
    }
#pragma GCC unroll 3
    for (int o = 0; o < 3; o++) ZR(A_LD + o) = LD[o];
  }
  // ---- reverse, per output: the adaptive law and its projection, the memberships, the sliding variable ----
  for (int o = 0; o < 3; o++) {
    const T* w = S0 + (PSS_W + o * nr) * TILE;
    T* Lw = LS + (PSS_W + o * nr) * TILE;
    const T* me = M + (2 * o) * n * TILE;
    const T* mde = M + (2 * o + 1) * n * TILE;
    const T* nn = N2 + o * TILE;
    const T* dot = Z + (A_SD + o) * TILE;
    if (!projected[o]) {        // the scale 1, no G3 term (the square root only where a lane projected)
#pragma omp simd
      for (int j = 0; j < TILE; j++) {
        ZR(A_SC) = T(1);
        ZR(A_G3) = T(0);
        ZR(A_SMU) = T(0);
      }
    } else
#pragma omp simd
    for (int j = 0; j < TILE; j++) {
      const T M0 = C(PS_M0);
      const bool proj = nn[j] > M0 * M0;
      const T rs = T(1) / std::sqrt(maxv(nn[j], M0 * M0));
      ZR(A_SC) = proj ? M0 * rs : T(1);
      ZR(A_G3) = proj ? M0 * rs * rs * rs * dot[j] : T(0);
      LC[PS_M0 * TILE + j] += proj ? dot[j] * rs : T(0);
      ZR(A_SMU) = T(0);
    }
    T* Lm = Z + A_LM * TILE;                  // the memberships' cotangents: e's n rows, then de's
    for (int k = 0; k < 2 * n; k++)
#pragma omp simd
      for (int j = 0; j < TILE; j++) Lm[k * TILE + j] = T(0);
    if (!projected[o]) {
      // no lane projected (the scale is 1, G3 = 0): Lw' passes to w + lambda mu sigma unchanged, and
      // with c = lambda sigma the sums factor over the rules mu_(i n + k) = m_e,i m_de,k:
      // L m_e,i = c sum_k Lw'_r m_de,k + lD sum_k w_r m_de,k, L m_de,k = sum_i (c Lw'_r + lD w_r) m_e,i,
      // L (lambda sigma) = sum_i m_e,i sum_k Lw'_r m_de,k, Lw_r = Lw'_r + lD mu_r
      T* bi = Z + A_AI * TILE;
      T* ai = Z + A_ACC * TILE;
      if (n == 5) {     // the same, fused: a lane's memberships and sums in registers (bitwise the same)
#pragma omp simd
        for (int j = 0; j < TILE; j++) {
          const T c = (hc * C(PS_RATE)) * ZR(A_SIG + o), lD = ZR(A_LD + o);
          T m0[5], m1[5], l1[5], smu = T(0);
#pragma GCC unroll 5
          for (int k = 0; k < 5; k++) {
            m0[k] = me[k * TILE + j];
            m1[k] = mde[k * TILE + j];
            l1[k] = T(0);
          }
#pragma GCC unroll 5
          for (int i = 0; i < 5; i++) {
            T b = T(0), a = T(0);
#pragma GCC unroll 5
            for (int k = 0; k < 5; k++) {
              const T wo = w[(i * 5 + k) * TILE + j], lw = Lw[(i * 5 + k) * TILE + j];
              b += lw * m1[k];
              a += wo * m1[k];
              l1[k] += (c * lw + lD * wo) * m0[i];
              Lw[(i * 5 + k) * TILE + j] = lw + (lD * m0[i]) * m1[k];
            }
            Lm[i * TILE + j] = c * b + lD * a;
            smu += m0[i] * b;
          }
#pragma GCC unroll 5
          for (int k = 0; k < 5; k++) Lm[(5 + k) * TILE + j] = l1[k];
          ZR(A_SMU) += smu;
        }
      } else
      for (int i = 0; i < n; i++) {
#pragma omp simd
        for (int j = 0; j < TILE; j++) { bi[j] = T(0); ai[j] = T(0); }
        for (int k = 0; k < n; k++) {
          const int r = i * n + k;
#pragma omp simd
          for (int j = 0; j < TILE; j++) {
            const T c = (hc * C(PS_RATE)) * ZR(A_SIG + o), lD = ZR(A_LD + o);
            const T m0 = me[i * TILE + j], m1 = mde[k * TILE + j], wo = w[r * TILE + j], lw = Lw[r * TILE + j];
            bi[j] += lw * m1;
            ai[j] += wo * m1;
            Lm[(n + k) * TILE + j] += (c * lw + lD * wo) * m0;
            Lw[r * TILE + j] = lw + (lD * m0) * m1;
          }
        }
#pragma omp simd
        for (int j = 0; j < TILE; j++) {
          const T c = (hc * C(PS_RATE)) * ZR(A_SIG + o), lD = ZR(A_LD + o), m0 = me[i * TILE + j];
          Lm[i * TILE + j] = c * bi[j] + lD * ai[j];
          ZR(A_SMU) += m0 * bi[j];
        }
      }
    } else
    for (int i = 0; i < n; i++)
      for (int k = 0; k < n; k++) {
        const int r = i * n + k;
#pragma omp simd
        for (int j = 0; j < TILE; j++) {
          const T lam = hc * C(PS_RATE), sig = ZR(A_SIG + o), lD = ZR(A_LD + o);
          const T m0 = me[i * TILE + j], m1 = mde[k * TILE + j], mu = m0 * m1, wo = w[r * TILE + j];
          const T wt = wo + ((lam * sig) * m0) * m1;     // the forward's rounding (psmc_fuzzy)
          const T lwt = ZR(A_SC) * Lw[r * TILE + j] - ZR(A_G3) * wt;
          Lw[r * TILE + j] = lwt + lD * mu;    // D_hat = sum_r w_r mu_r with the weights before the update
          const T lmu = lwt * lam * sig + lD * wo;
          ZR(A_SMU) += lwt * mu;
          Lm[i * TILE + j] += lmu * m1;
          Lm[(n + k) * TILE + j] += lmu * m0;
        }
      }
    // the memberships m_k = g_k / sum g, g_k = exp(-z_k^2 / 2), z_k = (x - c_k) / width_k
    for (int in = 0; in < 2; in++) {
      const T* m = in == 0 ? me : mde;
      const T* Lmi = Lm + in * n * TILE;
      const T* xv = Z + (in == 0 ? A_E + o : A_DE + o) * TILE;
      T* sd = Z + A_SDOT * TILE;
      T* lx = Z + (A_LXI + in) * TILE;
#pragma omp simd
      for (int j = 0; j < TILE; j++) { sd[j] = T(0); lx[j] = T(0); }
      for (int k = 0; k < n; k++)
#pragma omp simd
        for (int j = 0; j < TILE; j++) sd[j] += Lmi[k * TILE + j] * m[k * TILE + j];
      for (int k = 0; k < n; k++) {
        const int rc = CEN + (2 * o + in) * n + k, rw = WID + (2 * o + in) * n + k;
#pragma omp simd
        for (int j = 0; j < TILE; j++) {
          const T iq = C(rw), dx = xv[j] - C(rc), z = dx * iq;
          const T llm = (Lmi[k * TILE + j] - sd[j]) * m[k * TILE + j];
          const T lz = -z * llm;
          lx[j] += iq * lz;
          LC[rc * TILE + j] -= iq * lz;
          LC[rw * TILE + j] += dx * lz;
        }
      }
    }
#pragma omp simd
    for (int j = 0; j < TILE; j++) {
      const T lam = hc * C(PS_RATE), sig = ZR(A_SIG + o), lD = ZR(A_LD + o), iT = C(PS_IT);
      const T om = C(PS_OM), zeta = C(PS_ZETA), ieps = C(PS_IEPS + o), sv = ZR(A_SV + o);
      LC[PS_RATE * TILE + j] += hc * sig * ZR(A_SMU);
      T lsig = lam * ZR(A_SMU);
      // D = base + D_hat + eta sw
      const T lbase = lD;
      LC[(PS_ETA + o) * TILE + j] += ZR(A_SW + o) * lD;
      const T lsw = C(PS_ETA + o) * lD;
      const T ls = sat ? ((sv > T(1) || sv < T(-1)) ? T(0) : lsw) : T(0);
      lsig += ls * ieps;                      // sv = sigma (1 / eps)
      LC[(PS_IEPS + o) * TILE + j] += sig * ls;
      // base = ((sigma (1 / T) + fh) + zk) - ddy_r
      lsig += lbase * iT;
      LC[PS_IT * TILE + j] += sig * lbase;
#pragma GCC unroll 4
      for (int i = 0; i < 4; i++) {
        LC[(PS_GM + 4 * o + i) * TILE + j] += ZR(A_F + i) * lbase;
        ZR(A_LF + i) += C(PS_GM + 4 * o + i) * lbase;
      }
      const T e = ZR(A_E + o), de = ZR(A_DE + o), k1 = C(PS_K1 + o), k0 = C(PS_K0 + o);
      T le = ZR(A_LXI) + k0 * lbase, lde = ZR(A_LXI + 1) + k1 * lbase;    // zk = k1 de + k0 e
      LC[(PS_K1 + o) * TILE + j] += de * lbase + e * lsig;
      LC[(PS_K0 + o) * TILE + j] += e * lbase + ZR(A_IE + o) * lsig;
      // sigma = de + k1 e + k0 int_e', int_e' = int_e + h e (the state's new value)
      lde += lsig;
      le += k1 * lsig;
      const T lie = k0 * lsig + LS[(PSS_INT + o) * TILE + j];
      LS[(PSS_INT + o) * TILE + j] = lie;
      le += hc * lie;
      // e = x_o - y_r, de = dx_o - dy_r
      LX[o * TILE + j] += le;
      LX[(7 + o) * TILE + j] += lde;
      const T yr = S0[(PSS_YR + o) * TILE + j], dyr = S0[(PSS_DYR + o) * TILE + j];
      // the reference: dy_r' = dy_r + h ddy_r, y_r' = y_r + h dy_r' (lowpass; else y_r' = y_r)
      const T lyr_new = LS[(PSS_YR + o) * TILE + j];
      const T ldyr_new = LS[(PSS_DYR + o) * TILE + j] + (lowpass ? hc * lyr_new : T(0));
      T lyr = lyr_new - le, ldyr = ldyr_new - lde;
      const T lddyr = hc * ldyr_new - lbase;
      if (lowpass) {
        // ddy_r = om^2 (yw - y_r) - 2 zeta om dy_r, yw = (P'P)^-1 P' zu
        const T lyw = om * om * lddyr;
        lyr -= om * om * lddyr;
        ldyr -= T(2) * zeta * om * lddyr;
        LC[PS_OM * TILE + j] += (T(2) * om * (ZR(A_YW + o) - yr) - T(2) * zeta * dyr) * lddyr;
        LC[PS_ZETA * TILE + j] -= T(2) * om * dyr * lddyr;
#pragma GCC unroll 4
        for (int i = 0; i < 4; i++) {
          LC[(PS_PINV + 4 * o + i) * TILE + j] += X[(3 + i) * TILE + j] * lyw;
          LX[(3 + i) * TILE + j] += C(PS_PINV + 4 * o + i) * lyw;
        }
      }
      LS[(PSS_YR + o) * TILE + j] = lyr;
      LS[(PSS_DYR + o) * TILE + j] = ldyr;
    }
  }
  // ---- reverse: the nominal model's forces F_i(d_i, v_i), the anti-roll bars' with them ----
#pragma omp simd
  for (int j = 0; j < TILE; j++) {
    const T lfa = ZR(A_LF) - ZR(A_LF + 1), lra = ZR(A_LF + 2) - ZR(A_LF + 3);
    LC[PS_ARBF * TILE + j] += (ZR(A_DM) - ZR(A_DM + 1)) * lfa;
    LC[PS_ARBR * TILE + j] += (ZR(A_DM + 2) - ZR(A_DM + 3)) * lra;
    const T lbar[4] = {C(PS_ARBF) * lfa, -(C(PS_ARBF) * lfa), C(PS_ARBR) * lra, -(C(PS_ARBR) * lra)};
#pragma GCC unroll 4
    for (int i = 0; i < 4; i++) {
      const T d = ZR(A_DM + i), v = ZR(A_VM + i), av = std::fabs(v), sq = ZR(A_SQ + i), l = ZR(A_LF + i);
      LC[PS_KS * TILE + j] += d * l;
      LC[PS_KN * TILE + j] += (d * d * d) * l;
      LC[PS_C1 * TILE + j] += v * l;
      LC[PS_C2 * TILE + j] += av * l;
      LC[PS_C3 * TILE + j] += ZR(A_VSQ + i) * l;
      const T ld = l * (C(PS_KS) + T(3) * C(PS_KN) * (d * d)) + lbar[i];
      const T lv = l * (C(PS_C1) + C(PS_C2) * sgn_abs(v) + C(PS_C3) * ((T(0.5) * av + meps) / (sq * sq * sq)));
#pragma GCC unroll 3
      for (int k = 0; k < 3; k++) {
        LC[(PS_PM + 3 * i + k) * TILE + j] += X[k * TILE + j] * ld + X[(7 + k) * TILE + j] * lv;
        LX[k * TILE + j] += C(PS_PM + 3 * i + k) * ld;
        LX[(7 + k) * TILE + j] += C(PS_PM + 3 * i + k) * lv;
      }
      LX[(3 + i) * TILE + j] -= ld;
      LX[(10 + i) * TILE + j] -= lv;
    }
  }
#undef ZR
#undef C
}

template <typename T>
static void control_adj(const Run<T>& r, bool uniform, const T* Cp, const T* S0, const T* X, const T* Q0, const T* LU,
                        T* LX, T* LS, T* LC, T* Z, const T* M) {
  with_flag(uniform, [&](auto uni) {
    constexpr bool U1 = decltype(uni)::value;
    if (r.kind == SKYHOOK) {
      if (r.ideal) skyhook_adj<T, true, U1>(Cp, X, LU, LX, LC);
      else skyhook_adj<T, false, U1>(Cp, X, LU, LX, LC);
    } else if (r.kind == LQR) {
      lqr_adj<T, U1>(Cp, X, Q0, LU, LX, LC);
    } else {
      with_flags(r.lowpass, r.sat, [&](auto lp, auto sat) {
        psmc_adj<T, decltype(lp)::value, decltype(sat)::value, U1>(Cp, S0, X, LU, LX, LS, LC, Z, M, r.nmf, r.hc,
                                                                  r.meps);
      });
    }
  });
}

template <typename T>
static void sample_adj_of(const Run<T>& r, bool advance, const T* P, const T* rec, const T* La3, T* LX, T* LA,
                          T* LU, T* LP, int64_t step) {
  const bool on = step >= r.k0;
  const T tl = r.travel ? r.tl : std::numeric_limits<T>::infinity();
  with_flags(advance, r.active, [&](auto adv, auto act) {
    sample_adj<T, decltype(adv)::value, decltype(act)::value>(P, rec, La3, LX, LA, LU, LP, step, on, r.E, r.h, r.h2,
                                                              r.h6, tl, r.fl);
  });
}

// The road samples of a stream, (L + 1, 4, B): what the rollout draws inside itself (road_next), for the
// XLA engine's forward mode (jax.jvp), which reads the road like a given one. (The adjoint's replay reads
// the tracks its forward pass kept: ReplayRoad.)
template <ffi::DataType DT>
ffi::Error RoadSamples(ffi::Buffer<ffi::U32> rkeys, ffi::Buffer<DT> rconst, ffi::Buffer<ffi::S32> rwhole,
                       int64_t road_tracks, int64_t road_history, int64_t threads, ffi::ResultBuffer<DT> q) {
  using T = ffi::NativeType<DT>;
  const auto qd = q->dimensions();
  if (qd.size() != 3 || qd[1] != 4 || rkeys.dimensions().size() != 2 || rkeys.dimensions()[0] != 2 ||
      rkeys.dimensions()[1] != qd[2] || rconst.dimensions().size() != 2 || rconst.dimensions()[0] != 3 ||
      rconst.dimensions()[1] != qd[2] || rwhole.dimensions().size() != 1 || rwhole.dimensions()[0] != qd[2] ||
      !(road_tracks == 2 || road_tracks == 4) || road_history < 2)
    return ffi::Error::InvalidArgument("road samples: q (L + 1, 4, B), keys (2, B), constants (3, B), delays (B)");
  const int64_t B = qd[2], L = qd[0] - 1;
  for (int64_t b = 0; b < B; b++)
    if (rwhole.typed_data()[b] < 0 || rwhole.typed_data()[b] > road_history - 2)
      return ffi::Error::InvalidArgument("road samples: a rear delay beyond the history");
  const int64_t n_tiles = (B + TILE - 1) / TILE;
  T* Q = q->typed_data();
  auto work = [&](int64_t first, int64_t stride) {
    RoadBuf<T> rb(static_cast<int>(road_tracks), static_cast<int>(road_history));
    Rows<T> qb(4 * TILE);
    for (int64_t tile = first; tile < n_tiles; tile += stride) {
      const int64_t lo = tile * TILE;
      const int n = static_cast<int>(std::min<int64_t>(TILE, B - lo));
      for (int j = 0; j < TILE; j++)
        rb.load(j, lo + std::min(j, n - 1), B, rkeys.typed_data(), rconst.typed_data(), rwhole.typed_data());
      rb.flat();
      for (int j = 0; j < n; j++)
        for (int i = 0; i < 4; i++) Q[i * B + lo + j] = T(0);
      for (int64_t m = 0; m < L; m++) {
        road_next(rb.view, m, qb.data());
        for (int i = 0; i < 4; i++)
          for (int j = 0; j < n; j++) Q[(m + 1) * 4 * B + i * B + lo + j] = qb[i * TILE + j];
      }
    }
  };
  run_workers(threads, n_tiles, work);
  return ffi::Error::Success();
}

// The road of the adjoint's replay from q: the wheels (L + 1, 4, B) of a given road (nt = 0), or the
// tracks (L + 1, nt, B) that the forward pass drew (Rollout's `tracks`): four independent ones are the
// wheels; of two, the rear wheels follow the front ones by `whole` samples and the fraction `frac`
// (road_next's ring: the same samples, the same rear_height).
template <typename T>
struct ReplayRoad {
  const T* Q;
  const T* frac;              // (B,), nt = 2
  const int32_t* whole;       // (B,), nt = 2
  int64_t B;
  int nt;
  // the road at sample s of the tile's lanes into dst (4, TILE)
  void at(int64_t s, const int64_t* lane, T* __restrict dst) const {
    const int rows = nt == 2 ? 2 : 4;
    const T* qs = Q + s * rows * B;
    for (int i = 0; i < rows; i++)
      for (int j = 0; j < TILE; j++) dst[i * TILE + j] = qs[i * B + lane[j]];
    if (nt != 2) return;
    for (int j = 0; j < TILE; j++) {
      const int64_t b = lane[j], k = s - whole[b];        // the front tracks' newer sample (0 before 0)
      for (int i = 0; i < 2; i++) {
        const T newer = k >= 0 ? Q[k * 2 * B + i * B + b] : T(0);
        const T older = k >= 1 ? Q[(k - 1) * 2 * B + i * B + b] : T(0);
        dst[(2 + i) * TILE + j] = rear_height(frac[b], newer, older);
      }
    }
  }
};

// The adjoint of Rollout (batch-last road q (L + 1, 4, B), from step 0, the last sample included) from
// the forward's checkpoints ckpt (L / K + 1, NCK, B) and the cotangents of its outputs: ct_x (14, B),
// ct_acc (NA, B), ct_filt (NSEC, 2, B), ct_cst (NS, B). Returns the cotangents of x_in, car (19, B: the
// static loads' rows 0), acc_in, filt_in, ctl and cst_in.
template <ffi::DataType DT>
ffi::Error RolloutVjp(ffi::Buffer<DT> q, ffi::Buffer<DT> car, ffi::Buffer<DT> ctl, ffi::Buffer<DT> sos,
                      ffi::Buffer<ffi::S32> chains, ffi::Buffer<DT> ckpt, ffi::Buffer<DT> ct_x,
                      ffi::Buffer<DT> ct_acc, ffi::Buffer<DT> ct_filt, ffi::Buffer<DT> ct_cst,
                      ffi::Buffer<DT> rconst, ffi::Buffer<ffi::S32> rwhole, double dt, double eps,
                      int64_t k0, double travel_limit, double force_limit, int64_t quartic_chain,
                      int64_t quartic_row, int64_t threads, int64_t kind, int64_t n_sub, int64_t flags,
                      int64_t n_mf, double model_eps, int64_t ck_every, int64_t road_tracks, ffi::ResultBuffer<DT> lx0,
                      ffi::ResultBuffer<DT> lcar, ffi::ResultBuffer<DT> lacc0, ffi::ResultBuffer<DT> lfilt0,
                      ffi::ResultBuffer<DT> lctl, ffi::ResultBuffer<DT> lcst0) {
  using T = ffi::NativeType<DT>;
  const auto qd = q.dimensions();
  if (!(road_tracks == 0 || road_tracks == 2 || road_tracks == 4) || qd.size() != 3 ||
      qd[1] != (road_tracks == 2 ? 2 : 4) || car.dimensions().size() != 2 || car.dimensions()[0] != NC)
    return ffi::Error::InvalidArgument("adjoint: q (L + 1, 4, B) or tracks (L + 1, 2 or 4, B), car (19, B)");
  const int64_t B = car.dimensions()[1], L = qd[0] - 1;
  if (road_tracks == 2) {
    if (rconst.dimensions().size() != 2 || rconst.dimensions()[0] != 3 || rconst.dimensions()[1] != B ||
        rwhole.dimensions().size() != 1 || rwhole.dimensions()[0] != B)
      return ffi::Error::InvalidArgument("adjoint: road constants (3, B) and delays (B) with two tracks");
    for (int64_t b = 0; b < B; b++)
      if (rwhole.typed_data()[b] < 0) return ffi::Error::InvalidArgument("adjoint: a negative rear delay");
  }
  const int64_t NA = ct_acc.dimensions()[0], NSEC = ct_filt.dimensions()[0];
  const int nch = static_cast<int>(chains.dimensions()[0]);
  const int nmf = static_cast<int>(n_mf);
  int64_t NCP = 0, NS = 0;
  if (!controller_sizes(kind, nmf, &NCP, &NS)) return ffi::Error::InvalidArgument("adjoint: unknown controller");
  const int64_t K = ck_every, NCK = NX + 4 + NA + 2 * NSEC + NS;
  if (qd[2] != B || K < 1 || ckpt.dimensions().size() != 3 || ckpt.dimensions()[0] != L / K + 1 ||
      ckpt.dimensions()[1] != NCK || ckpt.dimensions()[2] != B || NA < N_FIXED || n_sub < 1 ||
      ctl.dimensions()[0] != std::max<int64_t>(NCP, 1) || ct_cst.dimensions()[0] != std::max<int64_t>(NS, 1) ||
      sos.dimensions()[0] != NSEC)
    return ffi::Error::InvalidArgument("adjoint: inconsistent shapes of q, checkpoints, cotangents or constants");
  const Chains<T> f{sos.typed_data(), chains.typed_data(), nch, static_cast<int>(quartic_chain),
                    static_cast<int>(quartic_row)};
  const T fl = force_limit > 0 ? T(force_limit) : std::numeric_limits<T>::infinity();
  const Run<T> run{f, T(dt), T(0.5 * dt), T(dt / 6.0), T(eps), T(travel_limit), std::numeric_limits<T>::max(), fl,
                   T(dt * static_cast<double>(n_sub)), T(model_eps), k0, n_sub, static_cast<int>(kind), nmf,
                   kind != PASSIVE, travel_limit > 0, bool(flags & 1), bool(flags & 2), bool(flags & 4)};
  const int64_t n_tiles = (B + TILE - 1) / TILE;
  const ReplayRoad<T> road{q.typed_data(), road_tracks == 2 ? rconst.typed_data() + 2 * B : nullptr,
                           road_tracks == 2 ? rwhole.typed_data() : nullptr, B, static_cast<int>(road_tracks)};
  const T* CK = ckpt.typed_data();
  const int64_t RM = R_Y + nch + NS;             // the memberships' rows (PSMC: 6 n_mf) in a record
  // record rows per sample; PSMC: the memberships (6 n_mf), D (3) and the weights' squared norms (3)
  const int64_t RS = RM + (kind == PSMC ? 6 * nmf + 6 : 0);
  const unsigned fpmode = JAXSUSP_GET_FPMODE();
  auto work = [&](int64_t first, int64_t stride) {
    JAXSUSP_SET_FPMODE(fpmode);
    Tile<T> t(NA, NSEC, NCP, NS, static_cast<int>(kind));
    Rows<T> LX(NX * TILE), LA(NA * TILE), LFl(std::max<int64_t>(NSEC, 1) * 2 * TILE),
        LS(std::max<int64_t>(NS, 1) * TILE), LU(4 * TILE), LP(NPD * TILE), LC(std::max<int64_t>(NCP, 1) * TILE),
        La3(3 * TILE), rec(static_cast<size_t>(K * RS) * TILE), ZA(kind == PSMC ? A_N * TILE : 1);
    int64_t lane[TILE];
    for (int64_t tile = first; tile < n_tiles; tile += stride) {
      const int64_t lo = tile * TILE;
      const int n = static_cast<int>(std::min<int64_t>(TILE, B - lo));
      for (int j = 0; j < TILE; j++) lane[j] = lo + std::min(j, n - 1);
      auto load = [&](T* dst, const T* src, int64_t rows) {
        for (int64_t r = 0; r < rows; r++)
          for (int j = 0; j < TILE; j++) dst[r * TILE + j] = src[r * B + lane[j]];
      };
      load(t.P.data(), car.typed_data(), NC);
      if (NCP) load(t.Cp.data(), ctl.typed_data(), NCP);
      t.set_uniform(NCP);
      load(LX.data(), ct_x.typed_data(), NX);
      load(LA.data(), ct_acc.typed_data(), NA);
      load(LFl.data(), ct_filt.typed_data(), 2 * NSEC);
      if (NS) load(LS.data(), ct_cst.typed_data(), NS);
      std::fill(LU.begin(), LU.end(), T(0));
      std::fill(LP.begin(), LP.end(), T(0));
      std::fill(LC.begin(), LC.end(), T(0));
      for (int64_t seg = L / K; seg >= 0; seg--) {
        const int64_t s0 = seg * K, s1 = std::min<int64_t>(s0 + K, L + 1);
        checkpoint_io(t, const_cast<T*>(CK) + seg * NCK * B, B, lane, n, false, NA, NSEC, NS);
        t.forget_weight_bounds();                  // the segment's weights are the checkpoint's
        road.at(s0, lane, t.qa.data());
        // PSMC's state: updated from the record's slot of one control instant straight into the next's
        // (the segment's last into t.S, copied to the first slot by then); `cur` holds it (first: the
        // checkpoint's, in t.S)
        T* cur = t.S.data();
        for (int64_t s = s0; s < s1; s++) {        // replay, recording
          T* R = rec.data() + (s - s0) * RS * TILE;
          const bool last = s == L;
          if (last) std::copy(t.qa.begin(), t.qa.end(), t.qb.begin());
          else road.at(s + 1, lane, t.qb.data());
          std::copy(t.X.begin(), t.X.end(), R + R_X * TILE);
          std::copy(t.qa.begin(), t.qa.end(), R + R_QA * TILE);
          std::copy(t.qb.begin(), t.qb.end(), R + R_QB * TILE);
          for (int k = 0; k < 12; k++) std::copy_n(t.A.data() + PEAK_ROWS[k] * TILE, TILE, R + (R_PK + k) * TILE);
          std::copy_n(t.A.data() + U_PREV * TILE, 4 * TILE, R + R_UP * TILE);
          const bool fuzzy_instant = kind == PSMC && !last && s % n_sub == 0;   // PSMC updates here
          if (fuzzy_instant) {                      // its state before the update
            T* here = R + (R_Y + nch) * TILE;
            if (cur != here) std::copy_n(cur, NS * TILE, here);
            t.s_in = here;
            t.s_out = s + n_sub < s1 ? here + n_sub * RS * TILE : t.S.data();   // S: copied, free
            cur = t.s_out;
          }
          t.yout = R + R_Y * TILE;
          t.mout = R + RM * TILE;
          run_sample(run, t, s, last);
          std::copy(t.U.begin(), t.U.end(), R + R_U * TILE);
          if (fuzzy_instant) {                      // the fuzzy system's values at this control instant
            std::copy_n(t.Z.data() + SC_BASE * TILE, 3 * TILE, R + (RM + 6 * nmf) * TILE);
            std::copy_n(t.Z.data() + SC_N2 * TILE, 3 * TILE, R + (RM + 6 * nmf + 3) * TILE);
          }
          std::swap(t.qa, t.qb);
        }
        t.yout = nullptr;
        t.mout = nullptr;
        t.s_in = t.s_out = nullptr;
        for (int64_t s = s1 - 1; s >= s0; s--) {   // the samples' adjoints, in reverse
          const T* R = rec.data() + (s - s0) * RS * TILE;
          const bool last = s == L;
          filter_adj(LA.data(), LFl.data(), La3.data(), R + R_Y * TILE, s >= k0, f);
          sample_adj_of(run, !last, t.P.data(), R, La3.data(), LX.data(), LA.data(), LU.data(), LP.data(), s);
          if (run.active && !last && s % n_sub == 0) {
            control_adj(run, t.uniform, t.Cp.data(), R + (R_Y + nch) * TILE, R + R_X * TILE, R + R_QA * TILE,
                        LU.data(), LX.data(), LS.data(), LC.data(), ZA.data(), R + RM * TILE);
            std::fill(LU.begin(), LU.end(), T(0));
          }
        }
      }
      auto store = [&](T* dst, const T* src, int64_t rows) {
        for (int64_t r = 0; r < rows; r++)
          for (int j = 0; j < n; j++) dst[r * B + lo + j] = src[r * TILE + j];
      };
      store(lx0->typed_data(), LX.data(), NX);
      // LP's rows: the car's rows 0 .. NPD_FIRST - 1, then its anti-roll bars' (CAR_ARB ...); the static loads' 0
      store(lcar->typed_data(), LP.data(), NPD_FIRST);
      for (int r = NPD_FIRST; r < CAR_ARB; r++)
        for (int j = 0; j < n; j++) lcar->typed_data()[r * B + lo + j] = T(0);
      store(lcar->typed_data() + CAR_ARB * B, LP.data() + NPD_FIRST * TILE, NPD - NPD_FIRST);
      store(lacc0->typed_data(), LA.data(), NA);
      store(lfilt0->typed_data(), LFl.data(), 2 * NSEC);
      store(lctl->typed_data(), LC.data(), std::max<int64_t>(NCP, 1));
      store(lcst0->typed_data(), LS.data(), std::max<int64_t>(NS, 1));
    }
  };
  run_workers(threads, n_tiles, work);
  return ffi::Error::Success();
}
