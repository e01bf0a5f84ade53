"""Truth plant: valve-controlled cylinder with LuGre friction, and its fixed-step integrator.

State ``x = [y, v, P1, P2, z, xv]`` (m, m/s, Pa, Pa, m, V) as one array.

The substep integrator is classical RK4 on ``(y, v, P1, P2)``; the two fast states
are advanced by their exact solutions instead of by RK4 stages:

* the valve spool ``xv`` obeys ``tau_v dxv = us - xv`` with the command ``us`` held
  (zero-order hold), so ``xv(s) = us + (xv0 - us) exp(-s/tau_v)`` is exact at every
  stage time s, including tau_v -> 0;
* the bristle state ``z`` at stage i is the exact frozen-velocity solution
  (:func:`friction.z_advance`) driven by the velocity that RK4 uses as stage i's
  position increment, so the scheme equals RK4 when the bristle dynamics are slow
  and stays stable (z tends to its steady state) when sigma0|v|/gF times the step
  is large. The end-of-step z is the RK4-weighted mean of the four stage
  velocities' exact updates. Order: 4 for the mechanical/hydraulic states when z is
  slow; the z coupling is first order in ``a h`` only where ``a h`` is small.

Pressures are clipped to ``[0, Ps]`` after each substep (anti-cavitation and
relief); square-root arguments are clipped at 0 with gradient-safe guards.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import friction as fr_mod
from .params import LoadParams, Params, PlantParams

TWO_PI = 2.0 * jnp.pi


def safe_sqrt(x):
    """sqrt(max(x, 0)) whose gradient is finite everywhere (0 at and below 0)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def valve_roots(P1, P2, sign_pos, p: PlantParams):
    """(R1, R2) orifice pressure roots [sqrt(Pa)] for spool sign (True: xv >= 0)."""
    # select the argument, then take one root: half the square roots of selecting roots
    R1 = safe_sqrt(jnp.where(sign_pos, p.Ps - P1, P1 - p.Pr))
    R2 = safe_sqrt(jnp.where(sign_pos, P2 - p.Pr, p.Ps - P2))
    return R1, R2


def chamber_volumes(y, p: PlantParams):
    """(V1, V2) [m^3], bounded away from zero so a run that left the stroke stays finite."""
    vmin = 1e-3 * jnp.minimum(p.V01, p.V02)
    return jnp.maximum(p.V01 + p.A1 * y, vmin), jnp.maximum(p.V02 - p.A2 * y, vmin)


def load_force(t, load: LoadParams):
    """Deterministic part of the external load d(t) [N] (the random part is added by the loop)."""
    step = jnp.where(t >= load.step_time, load.step_amp, 0.0)
    return load.d0 + step + load.sin_amp * jnp.sin(TWO_PI * load.sin_freq * t + load.sin_phase)


def mech_hyd_rhs(q, z, xv, d, prm: Params, m):
    """d/dt of ``q = [y, v, P1, P2]`` for given bristle state z, spool xv and load d.

    Args:
        q: array (4,) [m, m/s, Pa, Pa].
        z: bristle deflection [m].
        xv: spool position [V].
        d: external load force [N].
        prm: truth parameters.
        m: moving mass actually present [kg] (may differ from prm.plant.m).

    Returns:
        array (4,) of derivatives.
    """
    p = prm.plant
    y, v, P1, P2 = q[0], q[1], q[2], q[3]
    V1, V2 = chamber_volumes(y, p)
    R1, R2 = valve_roots(P1, P2, xv >= 0, p)
    Q1 = p.kq * xv * R1
    Q2 = p.kq * xv * R2
    leak = p.Ct * (P1 - P2)
    dP1 = p.beta / V1 * (Q1 - p.A1 * v - leak)
    dP2 = p.beta / V2 * (-Q2 + p.A2 * v + leak)
    Ff = fr_mod.force(v, z, prm.friction)
    dv = (p.A1 * P1 - p.A2 * P2 - Ff - p.B * v - d) / m
    return jnp.stack([v, dv, dP1, dP2])


def full_rhs(x, us, d, prm: Params, m):
    """d/dt of the six-state vector (for reference solvers and tests)."""
    q = mech_hyd_rhs(x[:4], x[4], x[5], d, prm, m)
    dz = fr_mod.bristle_derivative(x[1], x[4], prm.friction)
    dxv = (jnp.clip(us, -prm.plant.umax, prm.plant.umax) - x[5]) / prm.plant.tau_v
    return jnp.concatenate([q, jnp.stack([dz, dxv])])


def _valve_decay(s, tau):
    pos = tau > 0
    return jnp.where(pos, jnp.exp(-s / jnp.where(pos, tau, 1.0)), 0.0)


def substep(x, us, t, h, d_extra, prm: Params, m):
    """Advance the plant state by one fixed step h with the valve command held.

    Args:
        x: state array (6,) at time t.
        us: saturated valve command held over the step [V].
        t: time at the start of the step [s] (for the deterministic load).
        h: step [s].
        d_extra: additional load held over the step (random part) [N].
        prm: truth parameters.
        m: moving mass actually present [kg].

    Returns:
        state array (6,) at t + h.
    """
    fr = prm.friction
    q0, z0, xv0 = x[:4], x[4], x[5]
    tau = prm.plant.tau_v

    def xv_at(s):
        return us + (xv0 - us) * _valve_decay(s, tau)

    def deriv(q, z, s):
        return mech_hyd_rhs(q, z, xv_at(s), load_force(t + s, prm.load) + d_extra, prm, m)

    def z_at(v, s):
        return fr_mod.z_advance(z0, v, fr_mod.bristle_rate(v, fr), s)

    half = 0.5 * h
    k1 = deriv(q0, z0, 0.0)
    q2 = q0 + half * k1
    k2 = deriv(q2, z_at(q0[1], half), half)
    q3 = q0 + half * k2
    k3 = deriv(q3, z_at(q2[1], half), half)
    q4 = q0 + h * k3
    k4 = deriv(q4, z_at(q3[1], half * 2.0), h)
    q1 = q0 + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    dz = (z_at(q0[1], h) + 2.0 * z_at(q2[1], h) + 2.0 * z_at(q3[1], h) + z_at(q4[1], h)) / 6.0 - z0
    zb = fr_mod.z_bound(fr)
    z1 = jnp.clip(z0 + dz, -zb, zb)
    xv1 = xv_at(h)
    P = jnp.clip(q1[2:4], 0.0, prm.plant.Ps)
    return jnp.concatenate([q1[:2], P, jnp.stack([z1, xv1])])


def initial_state(prm: Params, dtype=None):
    """At rest at y0, both chambers at Ps/2, spool and bristles at zero."""
    p = prm.plant
    half = 0.5 * p.Ps
    zero = jnp.zeros_like(jnp.asarray(p.Ps, dtype=dtype))
    return jnp.stack([zero + p.y0, zero, zero + half, zero + half, zero, zero])
