"""Independent plain-Python reference of the truth plant (MODEL.md section 1).

Written from the equations of ``shared/MODEL.md`` section 1 only; it imports
nothing from ``ehss_jax.plant`` or ``ehss_jax.friction`` so that comparing the
engine with it is not a self-comparison. Scalar ``math`` on six states is much
faster than numpy arrays for the thousands of small ``solve_ivp`` calls the
tests make.

State ``x = [y, v, P1, P2, z, xv]`` (m, m/s, Pa, Pa, m, V)::

    V1 = V01 + A1*y            V2 = V02 - A2*y
    Q1 = kq*xv*R1              Q2 = kq*xv*R2
    R1 = sqrt(Ps-P1) if xv>=0 else sqrt(P1-Pr)
    R2 = sqrt(P2-Pr) if xv>=0 else sqrt(Ps-P2)          (arguments clipped at 0)
    dP1 = beta/V1 * ( Q1 - A1*v - Ct*(P1-P2))
    dP2 = beta/V2 * (-Q2 + A2*v + Ct*(P1-P2))
    m*dv = A1*P1 - A2*P2 - Ff - B*v - d
    tau_v*dxv = sat(u, umax) - xv
    gF(v) = Fc + (Fs-Fc)*exp(-(|v|/vs)^lam)
    dz    = v - sigma0*|v|*z / gF(v)
    Ff    = sigma0*z + sigma1*dz + sigma2*v
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

#: absolute tolerances per state [m, m/s, Pa, Pa, m, V]
ATOL = np.array([1e-12, 1e-12, 1e-2, 1e-2, 1e-14, 1e-12])
RTOL = 1e-10
#: the margin [Pa/s] by which a pinned chamber's free derivative must point inwards to release it
RELEASE_RATE = 1.0
#: how far [Pa] beyond a rail a free chamber's pressure must go to be pinned (below ATOL's 1e-2)
PIN_MARGIN = 1e-3


class Plant:
    """The six-state right-hand side and its analytic Jacobian for one parameter set.

    Args:
        plant: any object with the MODEL.md plant fields (A1, A2, m, Ps, Pr, beta,
            Ct, B, V01, V02, kq, tau_v, umax) as attributes.
        friction: any object with sigma0, sigma1, sigma2, Fc, Fs, vs, lam.
        d: constant external load force [N].
    """

    def __init__(self, plant, friction, d: float = 0.0):
        g = lambda obj, name: float(getattr(obj, name))  # noqa: E731
        self.A1, self.A2, self.m = g(plant, "A1"), g(plant, "A2"), g(plant, "m")
        self.Ps, self.Pr, self.beta = g(plant, "Ps"), g(plant, "Pr"), g(plant, "beta")
        self.Ct, self.B = g(plant, "Ct"), g(plant, "B")
        self.V01, self.V02, self.kq = g(plant, "V01"), g(plant, "V02"), g(plant, "kq")
        self.tau_v, self.umax = g(plant, "tau_v"), g(plant, "umax")
        self.s0, self.s1, self.s2 = g(friction, "sigma0"), g(friction, "sigma1"), g(friction, "sigma2")
        self.Fc, self.Fs, self.vs, self.lam = g(friction, "Fc"), g(friction, "Fs"), g(friction, "vs"), g(friction, "lam")
        self.d = float(d)
        assert self.tau_v > 0.0, "the reference keeps xv as an ODE state: tau_v must be > 0"

    # -- pieces ------------------------------------------------------------

    def sat(self, u: float) -> float:
        return min(max(u, -self.umax), self.umax)

    def stribeck(self, v: float) -> float:
        r = abs(v) / self.vs
        return self.Fc + (self.Fs - self.Fc) * math.exp(-(r ** self.lam))

    def initial_state(self) -> np.ndarray:
        h = 0.5 * self.Ps
        return np.array([0.0, 0.0, h, h, 0.0, 0.0])

    # -- right-hand side ---------------------------------------------------

    def make_rhs(self, us: float):
        """(fun, jac) for ``solve_ivp`` with the saturated command ``us`` held."""
        A1, A2, m, Ps, Pr, beta = self.A1, self.A2, self.m, self.Ps, self.Pr, self.beta
        Ct, B, V01, V02, kq, tau = self.Ct, self.B, self.V01, self.V02, self.kq, self.tau_v
        s0, s1, s2, Fc, dF, vs, lam, d = self.s0, self.s1, self.s2, self.Fc, self.Fs - self.Fc, self.vs, self.lam, self.d
        us = self.sat(us)
        sqrt, exp = math.sqrt, math.exp

        def fun(t, x):
            y, v, P1, P2, z, xv = x
            V1 = V01 + A1 * y
            V2 = V02 - A2 * y
            if xv >= 0.0:
                a1, a2 = Ps - P1, P2 - Pr
            else:
                a1, a2 = P1 - Pr, Ps - P2
            R1 = sqrt(a1) if a1 > 0.0 else 0.0
            R2 = sqrt(a2) if a2 > 0.0 else 0.0
            leak = Ct * (P1 - P2)
            dP1 = beta / V1 * (kq * xv * R1 - A1 * v - leak)
            dP2 = beta / V2 * (-kq * xv * R2 + A2 * v + leak)
            av = abs(v)
            gF = Fc + dF * exp(-((av / vs) ** lam))
            dz = v - s0 * av * z / gF
            Ff = s0 * z + s1 * dz + s2 * v
            dv = (A1 * P1 - A2 * P2 - Ff - B * v - d) / m
            return [v, dv, dP1, dP2, dz, (us - xv) / tau]

        def jac(t, x):
            y, v, P1, P2, z, xv = x
            V1 = V01 + A1 * y
            V2 = V02 - A2 * y
            pos = xv >= 0.0
            if pos:
                a1, a2, sg1, sg2 = Ps - P1, P2 - Pr, -1.0, 1.0
            else:
                a1, a2, sg1, sg2 = P1 - Pr, Ps - P2, 1.0, -1.0
            R1 = sqrt(a1) if a1 > 0.0 else 0.0
            R2 = sqrt(a2) if a2 > 0.0 else 0.0
            dR1 = sg1 * 0.5 / R1 if R1 > 0.0 else 0.0  # d R1 / d P1
            dR2 = sg2 * 0.5 / R2 if R2 > 0.0 else 0.0  # d R2 / d P2
            leak = Ct * (P1 - P2)
            N1 = kq * xv * R1 - A1 * v - leak
            N2 = -kq * xv * R2 + A2 * v + leak
            av = abs(v)
            sgn = 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)
            r = av / vs
            e = exp(-(r ** lam))
            gF = Fc + dF * e
            # d gF / d v
            dgF = -dF * e * lam * r ** (lam - 1.0) * sgn / vs if r > 0.0 else 0.0
            a = s0 * av / gF
            ddz_dz = -a
            ddz_dv = 1.0 - s0 * z * (sgn / gF - av * dgF / (gF * gF))
            J = np.zeros((6, 6))
            J[0, 1] = 1.0
            J[1, 1] = (-(s1 * ddz_dv + s2) - B) / m
            J[1, 2] = A1 / m
            J[1, 3] = -A2 / m
            J[1, 4] = -(s0 + s1 * ddz_dz) / m
            b1, b2 = beta / V1, beta / V2
            J[2, 0] = -b1 * A1 / V1 * N1
            J[2, 1] = -b1 * A1
            J[2, 2] = b1 * (kq * xv * dR1 - Ct)
            J[2, 3] = b1 * Ct
            J[2, 5] = b1 * kq * R1
            J[3, 0] = b2 * A2 / V2 * N2
            J[3, 1] = b2 * A2
            J[3, 2] = b2 * Ct
            J[3, 3] = b2 * (-kq * xv * dR2 - Ct)
            J[3, 5] = -b2 * kq * R2
            J[4, 1] = ddz_dv
            J[4, 4] = ddz_dz
            J[5, 5] = -1.0 / tau
            return J

        return fun, jac

    def hold(self, x0, us: float, t0: float, t1: float, method: str = "Radau"):
        """Integrate from t0 to t1 with the command ``us`` held (one ZOH interval)."""
        fun, jac = self.make_rhs(us)
        kw = dict(jac=jac) if method in ("Radau", "BDF", "LSODA") else {}
        sol = solve_ivp(fun, (t0, t1), x0, method=method, rtol=RTOL, atol=ATOL, **kw)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed on [{t0}, {t1}]: {sol.message}")
        return sol.y[:, -1], sol.nfev

    # -- pressures held inside [Pr, Ps] (cavitation and relief) -----------------

    def hold_projected(self, x0, us: float, t0: float, t1: float, method: str = "Radau"):
        """:meth:`hold` for the system whose chamber pressures cannot leave ``[Pr, Ps]``.

        MODEL.md's chamber equations can drive a pressure below the return pressure (the
        piston outruns the valve's flow: cavitation) or above the supply. The constrained
        system holds it at the rail while its free derivative points outwards and releases it
        when that derivative turns inwards. Integrated here as a hybrid system, mode by mode:
        a free chamber ends its mode when its pressure reaches a rail (an event), a pinned
        one when its free derivative changes sign (an event); each mode is its own
        ``solve_ivp`` call. Returns ``(x(t1), nfev, pinned_time, switches)``.
        """
        fun, jac = self.make_rhs(us)
        rails = (self.Pr, self.Ps)
        x = np.array(x0, dtype=float)
        pinned = [None, None]  # per chamber: None (free), or the index of the rail it is held at
        t, nfev, held, switches = t0, 0, 0.0, 0

        def settle_modes(tt, xx):
            # At the start of every mode, not only through events: when two chambers switch at
            # nearly one instant, the second one's condition can already hold where the first
            # one's event ends the solve, and an event function that starts past its root
            # never fires.
            dp = fun(tt, xx)
            for i in (0, 1):
                p = xx[2 + i]
                if pinned[i] is None:
                    if p <= rails[0] and dp[2 + i] <= 0.0:
                        pinned[i], xx[2 + i] = 0, rails[0]
                    elif p >= rails[1] and dp[2 + i] >= 0.0:
                        pinned[i], xx[2 + i] = 1, rails[1]
                elif (1.0 if pinned[i] == 0 else -1.0) * dp[2 + i] > RELEASE_RATE:
                    pinned[i] = None

        def mode_fun(tt, xx):
            d = fun(tt, xx)
            for i in (0, 1):
                if pinned[i] is not None:
                    d[2 + i] = 0.0
            return d

        def mode_jac(tt, xx):
            J = jac(tt, xx)
            for i in (0, 1):
                if pinned[i] is not None:
                    J[2 + i, :] = 0.0
            return J

        while t < t1:
            if switches > 1000:
                raise RuntimeError(f"more than 1000 mode switches in [{t0}, {t1}]: the modes chatter")
            settle_modes(t, x)
            events = []
            for i in (0, 1):
                if pinned[i] is None:
                    # pinned when it is PIN_MARGIN beyond a rail: a pressure released exactly at
                    # the rail must not count as reaching it again on rounding alone
                    for r, direction in ((0, -1.0), (1, 1.0)):
                        ev = (lambda tt, xx, i=i, r=r, o=direction * PIN_MARGIN: xx[2 + i] - rails[r] - o)
                        ev.terminal, ev.direction = True, direction
                        events.append((ev, i, None))
                else:
                    # released when the free derivative points inwards again, by a margin far
                    # below the pressure rates that matter (1 Pa/s): without it the located
                    # release time can fall just short of the sign change, the pressure dips
                    # out again at once, and the modes chatter
                    sgn = 1.0 if pinned[i] == 0 else -1.0
                    ev = (lambda tt, xx, i=i, sgn=sgn: sgn * fun(tt, xx)[2 + i] - RELEASE_RATE)
                    ev.terminal, ev.direction = True, 1.0
                    events.append((ev, i, pinned[i]))
            kw = dict(jac=mode_jac) if method in ("Radau", "BDF", "LSODA") else {}
            sol = solve_ivp(mode_fun, (t, t1), x, method=method, rtol=RTOL, atol=ATOL,
                            events=[e for e, _, _ in events], **kw)
            if not sol.success:
                raise RuntimeError(f"solve_ivp failed on [{t}, {t1}]: {sol.message}")
            nfev += sol.nfev
            t_end = float(sol.t[-1])
            if any(p is not None for p in pinned):
                held += t_end - t
            x = sol.y[:, -1].copy()
            if sol.status == 1:  # an event ended the mode
                k = next(j for j, te in enumerate(sol.t_events) if len(te))
                _, i, was = events[k]
                x = sol.y_events[k][0].copy()
                t_end = float(sol.t_events[k][0])
                if was is None:  # a free chamber reached a rail
                    r = 0 if abs(x[2 + i] - rails[0]) < abs(x[2 + i] - rails[1]) else 1
                    pinned[i], x[2 + i] = r, rails[r]
                else:
                    pinned[i] = None
                switches += 1
            t = t_end
        return x, nfev, held, switches
