"""Independent NumPy/SciPy reference of the 7-DOF nonlinear full car.

Written from ``shared/notes/model-and-controller.md`` section 1 and the seed article
(eqs 1-9) only, without looking at ``jaxsusp``: it exists to cross-check the JAX model.

State (article eq 9), everywhere in this module::

    x = [z, theta, phi, zu1, zu2, zu3, zu4, dz, dtheta, dphi, dzu1, dzu2, dzu3, dzu4]

Corners: 1 front-left, 2 front-right, 3 rear-left, 4 rear-right; heights positive up,
deviations from static equilibrium (gravity cancels).

Anti-roll bars (not in the article; optional keys ``arb_front``, ``arb_rear`` [N m/rad], default 0),
written from the physics of a torsion bar: the bar of an axle is twisted by the body's roll angle
phi against the axle's roll angle phi_axle = (zu_left - zu_right) / l (the angle of the line
through its two wheel centres, positive raising the left wheel like phi). It stores
k (phi - phi_axle)^2 / 2 and exerts the torque T = k (phi - phi_axle) on the axle's wheel pair,
-T on the body: on the body as the vertical force pair -T/l at the left corner, +T/l at the right
(a pure roll moment -T), on the wheels +T/l on the left wheel and -T/l on the right.

Contents
--------
PAPER                       article Table 1 parameters (dict)
rhs(t, x, p, u_fn, q_fn)    scalar, equation-by-equation right-hand side (the reference)
solve(p, q_fn, u_fn, t_eval, ...)   high-accuracy solve_ivp solution, returns (x, xdot)
half_sine_bump_left(...)    deterministic raised-cosine bump under the left wheels
linear_matrices(p)          hand-derived A, B, E of the linearised car (kn = c2 = c3 = 0)
mass_stiffness_damping(p)   M, K, C of the linearised car (generalised coords, 7x7)
modal_frequencies(p)        undamped natural frequencies [Hz], sorted
energy(x, p, q)             total mechanical energy
skyhook_addon, skyhook_ideal   actuator laws u_fn(t, x)
rk4_rollout_numpy(p, q, dt, u=None)   vectorised NumPy fixed-step RK4 over a batch
                                      (the benchmark peer; benchmarks/peers.py re-exports it)
"""
from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import eigh

PAPER = dict(m=1600., mu=45., ks=14000., kn=1000., kt=250000., c1=1600., c2=350., c3=350.,
             l=1.5, Jx=450., Jy=2100., a=1.4, b=1.7)

#: order used when parameters are passed as a plain tuple (e.g. to the numba peer)
PARAM_ORDER = ("m", "mu", "ks", "kn", "kt", "c1", "c2", "c3", "l", "Jx", "Jy", "a", "b")

STATE_NAMES = ("z", "theta", "phi", "zu1", "zu2", "zu3", "zu4",
               "dz", "dtheta", "dphi", "dzu1", "dzu2", "dzu3", "dzu4")


def params_tuple(p=None):
    """Parameters as a tuple in PARAM_ORDER (p: dict, default PAPER)."""
    p = PAPER if p is None else p
    return tuple(float(p[k]) for k in PARAM_ORDER)


# ----------------------------------------------------------------------------------------
# the reference right-hand side: plain scalar code, equation by equation
# ----------------------------------------------------------------------------------------
def rhs(t, x, p, u_fn=None, q_fn=None):
    """dx/dt of the full car (note section 1). u_fn(t, x) -> (4,) actuator forces [N],
    q_fn(t) -> (4,) road heights [m]; either may be None (zero)."""
    m, mu, ks, kn, kt = p["m"], p["mu"], p["ks"], p["kn"], p["kt"]
    c1, c2, c3 = p["c1"], p["c2"], p["c3"]
    l, Jx, Jy, a, b = p["l"], p["Jx"], p["Jy"], p["a"], p["b"]
    k_af, k_ar = p.get("arb_front", 0.0), p.get("arb_rear", 0.0)

    z, theta, phi = x[0], x[1], x[2]
    zu = (x[3], x[4], x[5], x[6])
    dz, dtheta, dphi = x[7], x[8], x[9]
    dzu = (x[10], x[11], x[12], x[13])

    U = np.zeros(4) if u_fn is None else np.asarray(u_fn(t, x), dtype=float)
    q = np.zeros(4) if q_fn is None else np.asarray(q_fn(t), dtype=float)

    # body corner heights and velocities (eqs 7-8, small angles)
    zc = (z - a * theta + (l / 2) * phi,
          z - a * theta - (l / 2) * phi,
          z + b * theta + (l / 2) * phi,
          z + b * theta - (l / 2) * phi)
    dzc = (dz - a * dtheta + (l / 2) * dphi,
           dz - a * dtheta - (l / 2) * dphi,
           dz + b * dtheta + (l / 2) * dphi,
           dz + b * dtheta - (l / 2) * dphi)

    # suspension forces (eqs 2-4)
    F = [0.0, 0.0, 0.0, 0.0]
    for i in range(4):
        d = zc[i] - zu[i]
        v = dzc[i] - dzu[i]
        F_spring = ks * d + kn * d ** 3
        F_damper = c1 * v + c2 * np.abs(v) + c3 * np.sqrt(np.abs(v)) * np.sign(v)
        F[i] = F_spring + F_damper - U[i]
    F1, F2, F3, F4 = F

    # anti-roll bars (module docstring): torques on the wheel pairs, twisted by body against axle roll
    T_front = k_af * (phi - (zu[0] - zu[1]) / l)
    T_rear = k_ar * (phi - (zu[2] - zu[3]) / l)

    # body (eq 1), the bars' reaction a pure roll moment -(T_front + T_rear)
    ddz = -(F1 + F2 + F3 + F4) / m
    ddtheta = (a * (F1 + F2) - b * (F3 + F4)) / Jy
    ddphi = ((l / 2) * (-F1 + F2 - F3 + F4) - T_front - T_rear) / Jx

    # wheels (eqs 5-6); with p["tyre_liftoff"] the tyre is a one-sided hard contact: the
    # compressive contact force F_s - kt (zu - q) is clipped at 0 (the wheel flies)
    if p.get("tyre_liftoff", False):
        g = p.get("g", 9.81)
        Fs = (m * g * b / (2 * (a + b)) + mu * g,) * 2 + (m * g * a / (2 * (a + b)) + mu * g,) * 2
        Ft = [max(Fs[i] - kt * (zu[i] - q[i]), 0.0) - Fs[i] for i in range(4)]
    else:
        Ft = [-kt * (zu[i] - q[i]) for i in range(4)]
    F_bar = (T_front / l, -T_front / l, T_rear / l, -T_rear / l)      # on the wheels, up positive
    ddzu = [(F[i] + Ft[i] + F_bar[i]) / mu for i in range(4)]

    return np.array([dz, dtheta, dphi, dzu[0], dzu[1], dzu[2], dzu[3],
                     ddz, ddtheta, ddphi, ddzu[0], ddzu[1], ddzu[2], ddzu[3]])


def solve(p, q_fn, u_fn, t_eval, rtol=1e-10, atol=1e-12, x0=None, method="DOP853",
          max_step=np.inf, breakpoints=None):
    """Accurate solution of the full car with scipy's solve_ivp.

    Returns (x (N, 14), xdot (N, 14)) at t_eval; xdot comes from rhs at the solution
    points, so xdot[:, 7:10] are the body accelerations (heave, pitch, roll).

    The integration restarts at every breakpoint (times where the input has kinks), taken
    from ``breakpoints`` or, when None, from ``q_fn.breakpoints`` if present, so the
    high-order method never steps across a kink in the road. DOP853 is the default: the
    sqrt(|v|) kink at v = 0 forces small steps near damper-velocity zero crossings, which
    an explicit method takes cheaply; the problem is not stiff at these tolerances.
    """
    t_eval = np.asarray(t_eval, dtype=float)
    t0, t1 = float(t_eval[0]), float(t_eval[-1])
    x0 = np.zeros(14) if x0 is None else np.asarray(x0, dtype=float).copy()
    if breakpoints is None:
        breakpoints = getattr(q_fn, "breakpoints", ())
    cuts = sorted(float(tb) for tb in breakpoints if t0 < tb < t1)
    edges = [t0] + cuts + [t1]

    f = lambda t, y: rhs(t, y, p, u_fn, q_fn)
    xs = np.empty((t_eval.size, 14))
    filled = np.zeros(t_eval.size, dtype=bool)
    x_start = x0
    for k, (ta, tb) in enumerate(zip(edges[:-1], edges[1:])):
        last = k == len(edges) - 2
        sel = (t_eval >= ta) & ((t_eval <= tb) if last else (t_eval < tb)) & ~filled
        te = np.concatenate([t_eval[sel], [tb]]) if not last else t_eval[sel]
        if tb <= ta:
            continue
        sol = solve_ivp(f, (ta, tb), x_start, method=method, t_eval=te if te.size else [tb],
                        rtol=rtol, atol=atol, max_step=max_step)
        if sol.status != 0:
            raise RuntimeError(f"solve_ivp failed on [{ta}, {tb}]: {sol.message}")
        n_sel = int(sel.sum())
        xs[sel] = sol.y[:, :n_sel].T
        filled |= sel
        x_start = sol.y[:, -1]
    xdot = np.array([rhs(t, x, p, u_fn, q_fn) for t, x in zip(t_eval, xs)])
    return xs, xdot


# ----------------------------------------------------------------------------------------
# road: a deterministic bump
# ----------------------------------------------------------------------------------------
def half_sine_bump_left(height, length, speed, start, wheelbase=3.1):
    """q_fn(t) for a raised-cosine bump under the LEFT wheels only.

    Front-left wheel (corner 1) at distance s = speed*t sees
    q = height/2*(1 - cos(2*pi*(s - start)/length)) for s in [start, start + length], else 0;
    the rear-left wheel (corner 3) sees the same wheelbase/speed seconds later. Right
    wheels (2, 4) stay at 0. Accepts scalar t (-> (4,)) or an array t (-> t.shape + (4,)).
    ``q_fn.breakpoints`` lists the times where q'' jumps (bump entry/exit, front and rear).
    """
    height, length, speed, start, wheelbase = map(float, (height, length, speed, start, wheelbase))

    def profile(s):
        xi = (s - start) / length
        inside = (xi >= 0.0) & (xi <= 1.0)
        return np.where(inside, 0.5 * height * (1.0 - np.cos(2.0 * np.pi * xi)), 0.0)

    def q_fn(t):
        t = np.asarray(t, dtype=float)
        s = speed * t
        out = np.zeros(t.shape + (4,))
        out[..., 0] = profile(s)
        out[..., 2] = profile(s - wheelbase)
        return out

    t_in, t_out = start / speed, (start + length) / speed
    delay = wheelbase / speed
    q_fn.breakpoints = (t_in, t_out, t_in + delay, t_out + delay)
    return q_fn


# ----------------------------------------------------------------------------------------
# linearised car, by hand
# ----------------------------------------------------------------------------------------
def corner_matrix(p):
    """T (4, 3) with [z1..z4] = T @ [z, theta, phi] (eqs 7-8, small angles)."""
    a, b, h = p["a"], p["b"], p["l"] / 2
    return np.array([[1.0, -a, h],
                     [1.0, -a, -h],
                     [1.0, b, h],
                     [1.0, b, -h]])


def mass_stiffness_damping(p):
    """M, K, C (7, 7) of the linearised car in generalised coordinates
    y = [z, theta, phi, zu1, zu2, zu3, zu4] (kn = c2 = c3 = 0).

    Spring energy ks/2 * sum_i (T_i y_b - zu_i)^2 + kt/2 * sum_i zu_i^2 gives
    K = [[ks T'T, -ks T'], [-ks T, (ks + kt) I]] and likewise C with c1 and no tyre term.
    Written out: T'T = [[4, 2(b-a), 0], [2(b-a), 2(a^2+b^2), 0], [0, 0, l^2]].
    An anti-roll bar's energy k/2 (g'y)^2, with the twist g'y = phi - (zu_left - zu_right)/l,
    adds k g g' to K (g = 1 at phi, -1/l and +1/l at its axle's left and right wheel).
    """
    m, mu, ks, kt, c1 = p["m"], p["mu"], p["ks"], p["kt"], p["c1"]
    a, b, l = p["a"], p["b"], p["l"]
    Jx, Jy = p["Jx"], p["Jy"]
    T = corner_matrix(p)
    TtT = np.array([[4.0, 2.0 * (b - a), 0.0],
                    [2.0 * (b - a), 2.0 * (a * a + b * b), 0.0],
                    [0.0, 0.0, l * l]])
    assert np.allclose(TtT, T.T @ T)
    M = np.diag([m, Jy, Jx, mu, mu, mu, mu])
    K = np.zeros((7, 7))
    K[:3, :3] = ks * TtT
    K[:3, 3:] = -ks * T.T
    K[3:, :3] = -ks * T
    K[3:, 3:] = (ks + kt) * np.eye(4)
    for k_bar, left in ((p.get("arb_front", 0.0), 3), (p.get("arb_rear", 0.0), 5)):
        g = np.zeros(7)
        g[2], g[left], g[left + 1] = 1.0, -1.0 / l, 1.0 / l
        K += k_bar * np.outer(g, g)
    C = np.zeros((7, 7))
    C[:3, :3] = c1 * TtT
    C[:3, 3:] = -c1 * T.T
    C[3:, :3] = -c1 * T
    C[3:, 3:] = c1 * np.eye(4)
    return M, K, C


def linear_matrices(p):
    """A (14, 14), B (14, 4), E (14, 4) with dx = A x + B u + E q for kn = c2 = c3 = 0.

    M ddy + C dy + K y = Bu_y u + Eq_y q with Bu_y = [T'; -I] (U_i pushes body up at its
    corner and wheel i down) and Eq_y = [0; kt I] (tyre force on the wheels).
    """
    M, K, C = mass_stiffness_damping(p)
    T = corner_matrix(p)
    Minv = np.diag(1.0 / np.diag(M))
    Bu_y = np.vstack([T.T, -np.eye(4)])
    Eq_y = np.vstack([np.zeros((3, 4)), p["kt"] * np.eye(4)])
    A = np.zeros((14, 14))
    A[:7, 7:] = np.eye(7)
    A[7:, :7] = -Minv @ K
    A[7:, 7:] = -Minv @ C
    B = np.zeros((14, 4))
    B[7:] = Minv @ Bu_y
    E = np.zeros((14, 4))
    E[7:] = Minv @ Eq_y
    return A, B, E


def modal_analysis(p):
    """(freqs [Hz] sorted, mode shapes (7, 7) columns, M-normalised) of K v = w^2 M v."""
    M, K, _ = mass_stiffness_damping(p)
    w2, V = eigh(K, M)
    return np.sqrt(w2) / (2.0 * np.pi), V


def modal_frequencies(p):
    """Undamped natural frequencies [Hz] of the 7 modes, ascending
    (for PAPER: heave, pitch, roll near 0.9-1.3 Hz, then four wheel-hop modes near 12 Hz)."""
    return modal_analysis(p)[0]


# ----------------------------------------------------------------------------------------
# energy and actuator laws
# ----------------------------------------------------------------------------------------
def energy(x, p, q=None):
    """Total mechanical energy [J] for x (..., 14) and road q (..., 4) (default 0):
    kinetic (heave, pitch, roll, 4 wheels) + ks/2 d^2 + kn/4 d^4 + kt/2 (zu - q)^2
    + the anti-roll bars' k/2 (phi - phi_axle)^2."""
    x = np.asarray(x, dtype=float)
    q = np.zeros(x.shape[:-1] + (4,)) if q is None else np.asarray(q, dtype=float)
    T = corner_matrix(p)
    zc = x[..., 0:3] @ T.T
    d = zc - x[..., 3:7]
    kin = 0.5 * (p["m"] * x[..., 7] ** 2 + p["Jy"] * x[..., 8] ** 2 + p["Jx"] * x[..., 9] ** 2
                 + p["mu"] * np.sum(x[..., 10:14] ** 2, axis=-1))
    pot = np.sum(0.5 * p["ks"] * d ** 2 + 0.25 * p["kn"] * d ** 4
                 + 0.5 * p["kt"] * (x[..., 3:7] - q) ** 2, axis=-1)
    phi, l = x[..., 2], p["l"]
    bars = (0.5 * p.get("arb_front", 0.0) * (phi - (x[..., 3] - x[..., 4]) / l) ** 2
            + 0.5 * p.get("arb_rear", 0.0) * (phi - (x[..., 5] - x[..., 6]) / l) ** 2)
    return kin + pot + bars


def _corner_velocities(x, p):
    a, b, h = p["a"], p["b"], p["l"] / 2
    dz, dth, dph = x[7], x[8], x[9]
    return np.array([dz - a * dth + h * dph,
                     dz - a * dth - h * dph,
                     dz + b * dth + h * dph,
                     dz + b * dth - h * dph])


def skyhook_addon(c_sky, p):
    """u_fn: U_i = -c_sky * dz_i (absolute body-corner velocity), on top of the passive
    damper. Works for x of shape (14,) -> (4,) and (14, B) -> (4, B)."""
    def u_fn(t, x):
        return -c_sky * _corner_velocities(x, p)
    return u_fn


def skyhook_ideal(c_sky, p):
    """u_fn: U_i = c1 * v_i - c_sky * dz_i (cancels the linear passive damper, then acts as
    a skyhook damper; the nonlinear damper terms c2, c3 remain). Since F_i contains
    c1 v_i - U_i, the net linear damper force is c_sky * dz_i, resisting absolute body motion."""
    def u_fn(t, x):
        dzc = _corner_velocities(x, p)
        v = dzc - x[10:14]
        return p["c1"] * v - c_sky * dzc
    return u_fn


# ----------------------------------------------------------------------------------------
# vectorised NumPy fixed-step RK4 (benchmark peer)
# ----------------------------------------------------------------------------------------
def _rhs_batch(x, q, U, c):
    """Batched dx/dt, x (14, B), q (4, B), U (4, B) or None; c: precomputed constants."""
    T, TT, minv_b, ks, kn, c1, c2, c3, kt, inv_mu = c
    d = T @ x[0:3] - x[3:7]
    v = T @ x[7:10] - x[10:14]
    F = ks * d + kn * d * d * d + c1 * v + c2 * np.abs(v) + c3 * np.sqrt(np.abs(v)) * np.sign(v)
    if U is not None:
        F = F - U
    out = np.empty_like(x)
    out[0:7] = x[7:14]
    out[7:10] = minv_b * (TT @ F)          # TT = -T', minv_b = 1/[m, Jy, Jx] as (3, 1)
    out[10:14] = inv_mu * (F - kt * (x[3:7] - q))
    return out


def rk4_rollout_numpy(p, q, dt, u=None, x0=None):
    """Fixed-step RK4 of the full car over a batch, plain vectorised NumPy (the article's car: no
    anti-roll bars, whatever ``p`` holds).

    q: (B, T, 4) road heights sampled at t_k = k*dt, k = 0..T-1, linearly interpolated
       inside a step (stage 2/3 use (q_k + q_{k+1})/2, stage 4 uses q_{k+1}); T-1 steps.
    u: None (passive), an array (B, T, 4) of actuator forces (held constant over step k at
       u[:, k]), or a callable u(t, x) with x (14, B) -> (4, B) evaluated at every stage.
    x0: (14,) or (14, B) initial state (default: rest).
    The computation dtype is q's (float32 or float64). State kept batch-last, (14, B).

    Returns (acc (B, T, 3) body heave/pitch/roll accelerations at the sample times,
             x_final (B, 14)).
    """
    if isinstance(p, dict):
        pd = p
    else:
        pd = dict(zip(PARAM_ORDER, p))
    q = np.asarray(q)
    dtype = q.dtype if q.dtype in (np.float32, np.float64) else np.float64
    Bn, Tn, _ = q.shape
    qT = np.ascontiguousarray(q.transpose(1, 2, 0), dtype=dtype)          # (T, 4, B)
    uT = None
    u_call = callable(u)
    if u is not None and not u_call:
        uT = np.ascontiguousarray(np.asarray(u).transpose(1, 2, 0), dtype=dtype)
    ft = np.dtype(dtype).type
    T = corner_matrix(pd).astype(dtype)
    c = (T, np.ascontiguousarray(-T.T),
         (1.0 / np.array([pd["m"], pd["Jy"], pd["Jx"]])).astype(dtype)[:, None],
         *(ft(pd[k]) for k in ("ks", "kn", "c1", "c2", "c3", "kt")),
         ft(1.0 / pd["mu"]))
    h, h2, h6 = ft(dt), ft(dt / 2), ft(dt / 6)
    x = np.zeros((14, Bn), dtype=dtype)
    if x0 is not None:
        x[...] = np.asarray(x0, dtype=dtype).reshape(14, -1)
    acc = np.empty((Tn, 3, Bn), dtype=dtype)

    def U_at(t, xs, k):
        if u_call:
            return np.asarray(u(t, xs), dtype=dtype)
        return None if uT is None else uT[k]

    for k in range(Tn - 1):
        t = k * dt
        q0, q1 = qT[k], qT[k + 1]
        qm = ft(0.5) * (q0 + q1)
        k1 = _rhs_batch(x, q0, U_at(t, x, k), c)
        acc[k] = k1[7:10]
        xs = x + h2 * k1
        k2 = _rhs_batch(xs, qm, U_at(t + dt / 2, xs, k), c)
        xs = x + h2 * k2
        k3 = _rhs_batch(xs, qm, U_at(t + dt / 2, xs, k), c)
        xs = x + h * k3
        k4 = _rhs_batch(xs, q1, U_at(t + dt, xs, k), c)
        x = x + h6 * (k1 + 2 * k2 + 2 * k3 + k4)
    kl = Tn - 1
    acc[kl] = _rhs_batch(x, qT[kl], U_at(kl * dt, x, kl), c)[7:10]
    return acc.transpose(2, 0, 1), x.T.copy()
