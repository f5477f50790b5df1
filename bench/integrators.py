"""Reference integrators of the backup closed loop with its sensitivity, for the Table I comparison.

All return the state x_k (K+1, n) and the sensitivity Q_k = dPhi_{t_k}/dx (K+1, n, n) at t_k = k Ts.
They integrate the *continuous-time* closed loop d/dt [x; vec(Q)] = [f_pi(x); grad f_pi(x) Q], as the
authors' ode45 and CasADi set-ups did; the Koopman model learns the sampled-data loop (pi held over ts),
so accuracy is reported against that true flow for every method.

Quadrotor (`quadrotor_*`, `rk45_quadrotor`, `casadi_quadrotor`): the continuous NOMINAL closed loop of
`kcbf.systems.Quadrotor` (no ground effect) under `kcbf.backup.HoverPD`, written in CasADi symbolics; the
tight reference is `quadrotor_flow`, and bench/table1.py reports errors against both it and the 1 ms
zero-order-hold flow the Koopman model learned.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp


def dubins_closed_loop_rhs(v_max: float, a_max: float, r_max: float):
    """numpy d/dt [x; vec(Q)] for the Dubins car under max brake and turn."""
    w = r_max / v_max

    def rhs(t, s):
        X, Y, v, th = s[:4]
        Q = s[4:].reshape(4, 4)
        c, sn, sg = np.cos(th), np.sin(th), np.sign(v)
        f = np.array([v * c, v * sn, -a_max * sg, abs(v) * w])
        J = np.array([[0, 0, c, -v * sn], [0, 0, sn, v * c], [0, 0, 0, 0], [0, 0, sg * w, 0]])
        return np.concatenate([f, (J @ Q).ravel()])

    return rhs


def rk45_dubins(system, x0: np.ndarray, K: int, Ts: float, rtol: float = 1e-3, atol: float = 1e-6):
    """scipy RK45 (default tolerances unless given). The braking flow stops at v = 0 (S0); integrating
    sign(v) through zero would chatter, so the stop is a terminal event, after which the state is constant
    and the speed row of Q is zero (v stays 0 whatever v0)."""
    rhs = dubins_closed_loop_rhs(system.v_max, system.a_max, system.r_max)
    t_eval = np.arange(K + 1) * Ts
    s0 = np.concatenate([x0, np.eye(4).ravel()])
    out = np.empty((K + 1, 20))
    if x0[2] == 0.0:
        out[:] = s0
        out[:, 8:12] = 0.0
        return out[:, :4], out[:, 4:].reshape(-1, 4, 4)

    def stop(t, y):
        return y[2]

    stop.terminal = True
    sol = solve_ivp(
        rhs, (0.0, t_eval[-1]), s0, method="RK45", t_eval=t_eval, rtol=rtol, atol=atol, events=stop
    )
    m = sol.y.shape[1]
    out[:m] = sol.y.T
    if m <= K:
        last = (sol.y_events[0][0] if sol.y_events[0].size else sol.y[:, -1]).copy()
        last[2] = 0.0
        last[8:12] = 0.0
        out[m:] = last
    return out[:, :4], out[:, 4:].reshape(-1, 4, 4)


def casadi_dubins(
    system,
    K: int,
    Ts: float,
    method: str = "rk",
    steps_per_sample: int = 2,
    smoothing: float = 1e-6,
    opts: dict | None = None,
):
    """A CasADi Function x0 -> (X (n, K), dX/dx0 (n K, n)) over the sample grid t_1..t_K.

    method "rk": fixed-step RK4 (`steps_per_sample` per Ts; the authors used 20 steps over the horizon) on
    the vector field with sign(v), as the authors had it: after the stop the fixed steps chatter through
    v = 0, which shows in the accuracy column;
    method "cvodes": SUNDIALS CVODES (BDF) with forward sensitivities through CasADi's AD; CVODES cannot
    step through the sign discontinuity (CV_TOO_MUCH_WORK), so sign(v) is smoothed to tanh(v / smoothing)
    (m/s); `opts` adds integrator options (e.g. reltol, abstol)."""
    import casadi as ca

    w = system.r_max / system.v_max
    x = ca.SX.sym("x", 4)
    v, th = x[2], x[3]
    sg = ca.sign(v) if method == "rk" else ca.tanh(v / smoothing)
    f = ca.vertcat(v * ca.cos(th), v * ca.sin(th), -system.a_max * sg, v * sg * w)
    grid = [Ts * (k + 1) for k in range(K)]
    o = {"number_of_finite_elements": steps_per_sample} if method == "rk" else {}
    F = ca.integrator("F", method, {"x": x, "ode": f}, 0.0, grid, {**o, **(opts or {})})
    x0 = ca.MX.sym("x0", 4)
    X = F(x0=x0)["xf"]  # (4, K)
    J = ca.jacobian(ca.vec(X), x0)  # (4K, 4)
    return ca.Function("traj_sens", [x0], [X, J])


def _stop_tolerance(system, backup, ts: float) -> float:
    """The backup's stop rule: a speed within this of 0 after a hold is set to 0 (`BrakeAndTurn.snap`)."""
    tol = getattr(backup, "stop_tolerance", None)
    return (ts * system.a_max / 2 if tol is None else tol) * (1 + 1e-9)


def casadi_dubins_zoh(system, backup, K: int, Ts: float, ts: float, steps_per_hold: int = 1):
    """The SAMPLED-DATA backup loop the Koopman model learned (kcbf.backup.base.rollout): pi(x) held over each
    inner period ts, integrated by fixed-step RK4 (CasADi 'rk''s scheme, `steps_per_hold` steps per hold),
    then the speed clamp and the backup's stop rule, as CasADi SX expressions unrolled over the horizon;
    the sensitivity by CasADi's AD. A Function x0 -> (X (4, K), dX/dx0 (4 K, 4)), as `casadi_dubins`."""
    import casadi as ca

    w, a_max, v_max = system.r_max / system.v_max, system.a_max, system.v_max
    tol = _stop_tolerance(system, backup, ts)
    x0 = ca.SX.sym("x", 4)
    h = ts / steps_per_hold

    def f(x, u):
        return ca.vertcat(x[2] * ca.cos(x[3]), x[2] * ca.sin(x[3]), u[0], u[1])

    x, out = x0, []
    for _ in range(K):
        for _ in range(round(Ts / ts)):
            u = ca.vertcat(-a_max * ca.sign(x[2]), ca.fabs(x[2]) * w)
            for _ in range(steps_per_hold):
                k1 = f(x, u)
                k2 = f(x + h / 2 * k1, u)
                k3 = f(x + h / 2 * k2, u)
                k4 = f(x + h * k3, u)
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            v = ca.fmin(ca.fmax(x[2], -v_max), v_max)
            x = ca.vertcat(x[0], x[1], ca.if_else(ca.fabs(v) <= tol, 0, v), x[3])
        out.append(x)
    X = ca.horzcat(*out)
    return ca.Function("zoh_traj_sens", [x0], [X, ca.jacobian(ca.vec(X), x0)])


def rk45_dubins_zoh(
    system, backup, x0: np.ndarray, K: int, Ts: float, ts: float, rtol: float = 1e-3, atol: float = 1e-6
):
    """scipy RK45 on the SAMPLED-DATA backup loop: one solve_ivp per hold of ts (pi(x) held, so the field is
    smooth within it) on [x; vec(Q)] with dQ/dt = f_x Q + f_u (dpi/dx Q_start) (the held input's
    dependence on the state at the hold's start), then the clamp and the stop rule. -> xs (K+1, 4),
    Q (K+1, 4, 4)."""
    w, a_max, v_max = system.r_max / system.v_max, system.a_max, system.v_max
    tol = _stop_tolerance(system, backup, ts)
    x, Q = np.array(x0, dtype=np.float64), np.eye(4)
    xs, Qs = [x.copy()], [Q.copy()]
    for _ in range(K):
        for _ in range(round(Ts / ts)):
            v = x[2]
            u = np.array([-a_max * np.sign(v), abs(v) * w])
            dpi = np.zeros((2, 4))
            dpi[1, 2] = np.sign(v) * w  # d|v| w / dv; sign(v) is piecewise constant
            M = dpi @ Q  # the held input's sensitivity to x0

            def rhs(t, s, u=u, M=M):
                X, Y, vv, th = s[:4]
                c, sn = np.cos(th), np.sin(th)
                Qc = s[4:].reshape(4, 4)
                fx = np.array([[0, 0, c, -vv * sn], [0, 0, sn, vv * c], [0, 0, 0, 0], [0, 0, 0, 0]])
                fu = np.array([[0, 0], [0, 0], [1, 0], [0, 1]])
                return np.concatenate([[vv * c, vv * sn, u[0], u[1]], (fx @ Qc + fu @ M).ravel()])

            sol = solve_ivp(
                rhs, (0.0, ts), np.concatenate([x, Q.ravel()]), method="RK45", rtol=rtol, atol=atol
            )
            s = sol.y[:, -1]
            x, Q = s[:4].copy(), s[4:].reshape(4, 4).copy()
            if abs(x[2]) > v_max:  # the clamp: v no longer depends on x0
                x[2], Q[2] = np.clip(x[2], -v_max, v_max), 0.0
            if abs(x[2]) <= tol:  # the stop rule
                x[2], Q[2] = 0.0, 0.0
        xs.append(x.copy())
        Qs.append(Q.copy())
    return np.array(xs), np.array(Qs)


def casadi_outputs(fn, x0: np.ndarray, K: int):
    X, J = fn(x0)
    X = np.asarray(X).T  # (K, 4)
    Q = np.asarray(J).reshape(K, 4, 4)  # rows of vec(X) are (k, i) in column-major order of (4, K)
    xs = np.vstack([x0[None], X])
    Qs = np.concatenate([np.eye(4)[None], Q])
    return xs, Qs


# ---- quadrotor (16 states, HoverPD backup) -------------------------------------------------------------
def quadrotor_closed_loop_casadi(system, policy):
    """The quadrotor's continuous-time nominal backup closed loop f_pi(x) = f(x) + g(x) pi(x) in CasADi SX.

    `system` is a `kcbf.systems.Quadrotor` (nominal model: no ground effect, no noise, whatever the world
    simulator's settings), `policy` a `kcbf.backup.HoverPD`; the voltage clamp is fmin/fmax, so f_pi is
    piecewise smooth and its Jacobian is the one-sided derivative of the active piece (zero rows of the
    clamped voltages). The expressions follow `Quadrotor._rates` and `attitude_pd_voltages` term by term
    (same operations, same order), so they agree with the torch code to rounding
    (tests/test_bench_quadrotor.py).

    Returns (x, f, J, F, Jf): x the SX symbol (16,), f = f_pi(x) (16,), J = df/dx (16, 16), and CasADi
    Functions F: x (16,) -> f (16,) and Jf: x (16,) -> J (16, 16).
    """
    import casadi as ca

    s, p = system, policy
    x = ca.SX.sym("x", 16)
    ph, th, ps = x[3], x[4], x[5]
    cph, sph, cth, sth, cps, sps = ca.cos(ph), ca.sin(ph), ca.cos(th), ca.sin(th), ca.cos(ps), ca.sin(ps)
    w1, w2, w3 = x[9], x[10], x[11]
    Om = x[12:16]
    W = Om * Om
    # ---- backup pi(x): e_v = -(k_xy vb_x, k_xy vb_y, k_z v_z), vb = Rz(-psi) v
    vx, vy, vz = x[6], x[7], x[8]
    e0 = -p.k_velocity_xy * (cps * vx + sps * vy)
    e1 = -p.k_velocity_xy * (-sps * vx + cps * vy)
    e2 = -p.k_velocity_z * vz
    roll_err = -e1 - ph
    pitch_err = e0 - th
    u_z = e2 + p.hover_voltage / (cph * cth)
    u_r = p.k_attitude * roll_err - p.k_rate * w1
    u_p = p.k_attitude * pitch_err - p.k_rate * w2
    u_y = -p.k_yaw_rate * w3
    V = ca.vertcat(u_z - u_r - u_p - u_y, u_z - u_r + u_p + u_y, u_z + u_r + u_p - u_y, u_z + u_r - u_p + u_y)
    V = ca.fmin(ca.fmax(V, s.voltage_min), s.voltage_max)
    # ---- nominal f(x) + g(x) V
    a = sph * w2 + cph * w3
    sec = 1.0 / cth
    eta_dot = ca.vertcat(w1 + sth * sec * a, cph * w2 - sph * w3, a * sec)
    thrust = (W[0] + W[1] + W[2] + W[3]) * (s.k_f / s.mass)
    sc = sth * cph
    v_dot = ca.vertcat(
        thrust * (cps * sc + sps * sph), thrust * (sps * sc - cps * sph), thrust * (cth * cph) - s.gravity
    )
    T = s._torque_map.numpy()  # (4, 3): J^-1 tau = W @ T
    gy = s._gyro.numpy()
    gyro_terms = (w2 * w3, w1 * w3, w1 * w2)
    w_dot = ca.vertcat(
        *[sum(W[i] * float(T[i, j]) for i in range(4)) - float(gy[j]) * gyro_terms[j] for j in range(3)]
    )
    Om_dot = -s._motor_lin * Om - s._motor_quad * W + s.input_gain * V
    f = ca.vertcat(x[6:9], eta_dot, v_dot, w_dot, Om_dot)
    J = ca.jacobian(f, x)
    return x, f, J, ca.Function("f_pi", [x], [f]), ca.Function("df_pi", [x], [J])


def quadrotor_augmented_rhs(system, policy):
    """CasADi Function s (272,) -> d/dt s (272,) of the augmented system s = [x; vec(Q)], with
    dQ/dt = grad f_pi(x) Q. vec is COLUMN-major (CasADi's), i.e. Q = s[16:].reshape(16, 16, order="F")."""
    import casadi as ca

    x, f, J, _, _ = quadrotor_closed_loop_casadi(system, policy)
    Qv = ca.SX.sym("Q", 256)
    Q = ca.reshape(Qv, 16, 16)
    return ca.Function("aug_rhs", [ca.vertcat(x, Qv)], [ca.vertcat(f, ca.vec(ca.mtimes(J, Q)))])


class _AugmentedRHS:
    """solve_ivp right-hand side (t, s (272,)) -> (272,) calling one CasADi-generated Function per
    evaluation (the vector field and its Jacobian times Q in one call: the cheapest per-evaluation path
    from Python, so the timing measures the RK45 stepping, not a slow Python model)."""

    def __init__(self, system, policy):
        self.fn = quadrotor_augmented_rhs(system, policy)
        self.F = quadrotor_closed_loop_casadi(system, policy)[3]  # x (16,) -> f_pi(x), for the reference

    def __call__(self, t, s):
        return np.asarray(self.fn(s)).ravel()


_RHS_CACHE: dict = {}


def quadrotor_rhs(system, policy) -> _AugmentedRHS:
    """The solve_ivp right-hand side of `rk45_quadrotor` for (system, policy), built once and cached
    (building the CasADi Functions takes ~0.1 s); `.F` is f_pi alone, x (16,) -> (16, 1)."""
    key = (id(system), id(policy))
    if key not in _RHS_CACHE:
        _RHS_CACHE[key] = (_AugmentedRHS(system, policy), system, policy)  # hold refs so ids stay unique
    return _RHS_CACHE[key][0]


def rk45_quadrotor(
    system,
    policy,
    x0: np.ndarray,
    K: int,
    Ts: float,
    rtol: float = 1e-3,
    atol: float = 1e-6,
    method: str = "RK45",
    info: dict | None = None,
):
    """scipy solve_ivp on the augmented continuous nominal closed loop [x; vec(Q)] (272 states), Q(0) = I,
    with MATLAB ode45's default tolerances (RelTol 1e-3, AbsTol 1e-6, which are also scipy's) unless given,
    sampled at t_k = k Ts, k = 0..K (dense output between steps, like ode45 with a time vector).

    The right-hand side is the CasADi-generated f_pi and grad f_pi Q (`quadrotor_augmented_rhs`, one SX
    Function of ~3.6k instructions), one call per evaluation. That is the "ode45 analogue" chosen here: like
    the authors' ode45 it evaluates a generated model of f and its Jacobian once per stage, and it is the
    same f_pi the CasADi rows integrate, so the rows differ only in the integrator. (Measured here: ~70-120
    us per call from Python, ~290 calls per 1 s horizon at the default tolerances, so the evaluations are
    about two thirds of the time; the rest is scipy's stepping.)

    x0: (16,). Returns xs (K+1, 16) and Q (K+1, 16, 16) with Q_k = dPhi_{t_k}(x0)/dx0. `info`, if given,
    receives nfev (the number of right-hand-side evaluations).
    """
    rhs = quadrotor_rhs(system, policy)
    t_eval = np.arange(K + 1) * Ts
    s0 = np.concatenate([np.asarray(x0, dtype=np.float64), np.eye(16).ravel(order="F")])
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), s0, method=method, t_eval=t_eval, rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(f"rk45_quadrotor: solve_ivp failed: {sol.message}")
    if info is not None:
        info["nfev"] = int(sol.nfev)
    Y = sol.y.T  # (K+1, 272)
    return Y[:, :16].copy(), Y[:, 16:].reshape(K + 1, 16, 16).transpose(0, 2, 1).copy()


def quadrotor_flow(
    system,
    policy,
    x0: np.ndarray,
    K: int,
    Ts: float,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    method: str = "DOP853",
) -> np.ndarray:
    """Tight-tolerance reference of the continuous nominal closed-loop flow (state only, no sensitivity):
    x0 (16,) -> xs (K+1, 16) at t_k = k Ts."""
    F = quadrotor_rhs(system, policy).F
    t_eval = np.arange(K + 1) * Ts
    sol = solve_ivp(
        lambda t, x: np.asarray(F(x)).ravel(),
        (0.0, t_eval[-1]),
        np.asarray(x0, dtype=np.float64),
        method=method,
        t_eval=t_eval,
        rtol=rtol,
        atol=atol,
    )
    if not sol.success:
        raise RuntimeError(f"quadrotor_flow: solve_ivp failed: {sol.message}")
    return sol.y.T.copy()


class CasadiFlow:
    """x0 (16,) -> (xs (N+1, 16), Q (N+1, 16, 16)) at the output samples k = `ks` (N+1 indices into 0..K,
    ks[0] = 0), from a CasADi Function `fn`: x0 -> (X (16, N), dX/dx0 (16 N, 16)).

    `steps` is the number of integrator steps over the horizon for the fixed-step 'rk' method (None for
    the adaptive 'cvodes')."""

    def __init__(self, fn, ks: np.ndarray, steps: int | None, method: str):
        self.fn, self.ks, self.steps, self.method = fn, ks, steps, method

    def __call__(self, x0: np.ndarray):
        X, Jx = self.fn(x0)
        N = len(self.ks) - 1
        X = np.asarray(X).T  # (N, 16)
        Q = np.asarray(Jx).reshape(N, 16, 16)  # rows of vec(X) are (k, i) in column-major order of (16, N)
        return np.vstack([np.asarray(x0, dtype=np.float64)[None], X]), np.concatenate([np.eye(16)[None], Q])


def casadi_quadrotor(
    system, policy, K: int, Ts: float, method: str = "rk", steps: int | None = None, opts: dict | None = None
) -> CasadiFlow:
    """CasADi integrator of the continuous nominal quadrotor closed loop with its sensitivity (`CasadiFlow`).

    method "rk": CasADi's fixed-step RK4 ('rk'). `steps` = RK4 steps over the whole horizon K Ts, exactly
        (checked against the integrator's n_call_step at construction); default 20, the authors' setting
        (h = 0.05 s over 1 s). CasADi >= 3.6 reads `number_of_finite_elements` as a TARGET count over the
        whole grid and takes ceil(interval / (tf / nfe)) steps per output interval, which floating-point
        rounding pushes up (measured with CasADi 3.8: nfe = 20 on a 20-point grid gives 28 steps, nfe = 100
        on 100 points 180), so nfe = steps - 1 is passed, which gives exactly steps / N per interval.
        With steps < K the outputs are every K / steps samples (k = 0, 5, ..., 100 for the default:
        the authors' 20 steps cannot produce the 100 intermediate samples without interpolation); with
        steps a multiple of K, every sample k = 0..K (steps = K: one RK4 step per Ts = 0.01 s). The
        sensitivity is the derivative of the discrete RK4 map (CasADi's AD through the steps).
    method "cvodes": SUNDIALS CVODES (BDF, CasADi's default tolerances abstol 1e-8, reltol 1e-6 unless
        `opts` says otherwise) with forward sensitivities (16 directions) generated by CasADi; outputs at
        every sample k = 1..K.
    """
    import casadi as ca

    x, f, _, _, _ = quadrotor_closed_loop_casadi(system, policy)
    if method == "rk":
        steps = 20 if steps is None else int(steps)
        if steps < 1 or (steps % K if steps >= K else K % steps):
            raise ValueError(f"casadi_quadrotor: steps ({steps}) must be a multiple or a divisor of K ({K})")
        stride = 1 if steps >= K else K // steps
        o = {"number_of_finite_elements": max(1, steps - 1), **(opts or {})}  # see the docstring
    elif method == "cvodes":
        steps, stride, o = None, 1, dict(opts or {})
    else:
        raise ValueError(f"casadi_quadrotor: unknown method {method!r} (rk, cvodes)")
    ks = np.arange(0, K + 1, stride)
    grid = [float(Ts * k) for k in ks[1:]]
    F = ca.integrator("F", method, {"x": x, "ode": f}, 0.0, grid, o)
    if method == "rk":
        xh = np.r_[0, 0, 1, np.zeros(9), np.full(4, system.hover_speed)]
        F(x0=xh)
        taken = int(F.stats()["n_call_step"])
        if taken != steps:
            raise RuntimeError(f"casadi_quadrotor: CasADi 'rk' took {taken} steps, {steps} asked")
    x0 = ca.MX.sym("x0", 16)
    X = F(x0=x0)["xf"]  # (16, N)
    J = ca.jacobian(ca.vec(X), x0)  # (16 N, 16)
    return CasadiFlow(ca.Function("traj_sens", [x0], [X, J]), ks, steps, method)
