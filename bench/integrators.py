"""Reference integrators of the backup closed loop with its sensitivity, for the Table I comparison.

All return the state x_k (K+1, n) and the sensitivity Q_k = dPhi_{t_k}/dx (K+1, n, n) at t_k = k Ts.
They integrate the *continuous-time* closed loop d/dt [x; vec(Q)] = [f_pi(x); grad f_pi(x) Q], as the
authors' ode45 and CasADi set-ups did; the Koopman model learns the sampled-data loop (pi held over ts),
so accuracy is reported against that true flow for every method.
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
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), s0, method="RK45", t_eval=t_eval, rtol=rtol, atol=atol, events=stop)
    m = sol.y.shape[1]
    out[:m] = sol.y.T
    if m <= K:
        last = (sol.y_events[0][0] if sol.y_events[0].size else sol.y[:, -1]).copy()
        last[2] = 0.0
        last[8:12] = 0.0
        out[m:] = last
    return out[:, :4], out[:, 4:].reshape(-1, 4, 4)


def casadi_dubins(system, K: int, Ts: float, method: str = "rk", steps_per_sample: int = 2):
    """A CasADi Function x0 -> (X (n, K), dX/dx0 (n K, n)) over the sample grid t_1..t_K.

    method "rk": fixed-step RK4 (`steps_per_sample` per Ts; the authors used 20 steps over the horizon) on
    the vector field with sign(v), as the authors had it: after the stop the fixed steps chatter through
    v = 0, which shows in the accuracy column;
    method "cvodes": SUNDIALS CVODES (BDF) with forward sensitivities through CasADi's AD; CVODES cannot
    step through the sign discontinuity (CV_TOO_MUCH_WORK), so sign(v) is smoothed to tanh(v / 1e-6 m/s)."""
    import casadi as ca

    w = system.r_max / system.v_max
    x = ca.SX.sym("x", 4)
    v, th = x[2], x[3]
    sg = ca.sign(v) if method == "rk" else ca.tanh(v / 1e-6)
    f = ca.vertcat(v * ca.cos(th), v * ca.sin(th), -system.a_max * sg, v * sg * w)
    grid = [Ts * (k + 1) for k in range(K)]
    opts = {"number_of_finite_elements": steps_per_sample} if method == "rk" else {}
    F = ca.integrator("F", method, {"x": x, "ode": f}, 0.0, grid, opts)
    x0 = ca.MX.sym("x0", 4)
    X = F(x0=x0)["xf"]  # (4, K)
    J = ca.jacobian(ca.vec(X), x0)  # (4K, 4)
    return ca.Function("traj_sens", [x0], [X, J])


def casadi_outputs(fn, x0: np.ndarray, K: int):
    X, J = fn(x0)
    X = np.asarray(X).T  # (K, 4)
    Q = np.asarray(J).reshape(K, 4, 4)  # rows of vec(X) are (k, i) in column-major order of (4, K)
    xs = np.vstack([x0[None], X])
    Qs = np.concatenate([np.eye(4)[None], Q])
    return xs, Qs
