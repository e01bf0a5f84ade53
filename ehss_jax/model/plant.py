"""Truth plant: valve-controlled cylinder with LuGre friction, and its fixed-step integrator.

State ``x = [y, v, P1, P2, z, xv]`` (m, m/s, Pa, Pa, m, V) as one array.

The substep integrator is classical RK4 on ``(y, v, P1, P2)``; the two fast states
are advanced by their exact solutions instead of by RK4 stages:

* the valve spool ``xv`` obeys ``tau_v dxv = us - xv`` with the command ``us`` held
  (zero-order hold), so ``xv(s) = us + (xv0 - us) exp(-s/tau_v)`` is exact at every
  stage time s, including tau_v -> 0;
* the bristle state ``z`` at stage i is the exact frozen-velocity solution
  (:func:`friction.z_relax`) driven by the velocity that RK4 uses as stage i's
  position increment, so the scheme equals RK4 when the bristle dynamics are slow
  and stays stable (z tends to its steady state) when sigma0|v|/gF times the step
  is large. The end-of-step z is the RK4-weighted mean of the four stage
  velocities' exact updates. Order: 4 for the mechanical/hydraulic states when z is
  slow; the z coupling is first order in ``a h`` only where ``a h`` is small.

Pressures are clipped to ``[0, Ps]`` after each substep (anti-cavitation and
relief); square-root arguments are clipped at 0 with gradient-safe guards.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import friction as fr_mod
from .params import LoadParams, Params, PlantParams

TWO_PI = 2.0 * jnp.pi


@jax.custom_jvp
def safe_sqrt(x):
    """sqrt(max(x, 0)) whose derivative is finite everywhere (0 at and below 0).

    A custom JVP rather than the double-``where`` guard: the forward pass is one max and
    one root (the guard's compare and two selects ran 8 times per substep).
    """
    return jnp.sqrt(jnp.maximum(x, 0.0))


@safe_sqrt.defjvp
def _safe_sqrt_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    r = safe_sqrt(x)
    pos = x > 0
    return r, jnp.where(pos, 0.5 / jnp.where(pos, r, 1.0), 0.0) * dx


def valve_roots(P1, P2, sign_pos, p: PlantParams):
    """(R1, R2) orifice pressure roots [sqrt(Pa)] for spool sign (True: xv >= 0)."""
    # select the argument, then take one root: half the square roots of selecting roots
    R1 = safe_sqrt(jnp.where(sign_pos, p.Ps - P1, P1 - p.Pr))
    R2 = safe_sqrt(jnp.where(sign_pos, P2 - p.Pr, p.Ps - P2))
    return R1, R2


def load_force(t, load: LoadParams):
    """Deterministic part of the external load d(t) [N] (the random part is added by the loop)."""
    step = jnp.where(t >= load.step_time, load.step_amp, 0.0)
    return load.d0 + step + load.sin_amp * jnp.sin(TWO_PI * load.sin_freq * t + load.sin_phase)


def _valve_decay(s, tau):
    pos = tau > 0
    return jnp.where(pos, jnp.exp(-s / jnp.where(pos, tau, 1.0)), 0.0)


class Coefficients(NamedTuple):
    """Per-run constants of the substep, derived once outside the time loop.

    The substep runs ``config.substeps`` times per control sample; divisions by
    parameters and the valve's decay factors are therefore turned into products here
    (each is a (batch,) array under vmap, computed once instead of every stage).
    """

    h: Any
    A1: Any
    A2: Any
    Ps: Any
    Pr: Any
    kq: Any
    Ct: Any
    beta: Any
    B: Any
    V01: Any
    V02: Any
    vmin: Any
    inv_m: Any
    dec_half: Any  # exp(-h/2/tau_v), 0 for an ideal valve
    dec_full: Any  # exp(-h/tau_v)
    sigma0: Any
    sigma1: Any
    sigma2: Any
    Fc: Any
    dF: Any  # Fs - Fc
    inv_vs: Any
    lam: Any
    inv_sigma0: Any
    zb: Any
    load: LoadParams


def coefficients(prm: Params, m, h, lam=None) -> Coefficients:
    """The substep's constants for truth parameters ``prm``, moving mass ``m`` and step ``h``.

    ``lam``, when given as a Python number, replaces ``prm.friction.lam`` by a compile-time
    constant (see ``SimConfig.stribeck_exponent``).
    """
    p, fr = prm.plant, prm.friction
    dec_half = _valve_decay(0.5 * h, p.tau_v)
    return Coefficients(
        h=h, A1=p.A1, A2=p.A2, Ps=p.Ps, Pr=p.Pr, kq=p.kq, Ct=p.Ct, beta=p.beta, B=p.B, V01=p.V01,
        V02=p.V02, vmin=1e-3 * jnp.minimum(p.V01, p.V02), inv_m=1.0 / m, dec_half=dec_half,
        dec_full=_valve_decay(h, p.tau_v), sigma0=fr.sigma0, sigma1=fr.sigma1, sigma2=fr.sigma2,
        Fc=fr.Fc, dF=fr.Fs - fr.Fc, inv_vs=1.0 / fr.vs, lam=fr.lam if lam is None else lam, inv_sigma0=1.0 / fr.sigma0,
        zb=fr_mod.z_bound(fr), load=prm.load,
    )


def _friction_at(v, c: Coefficients):
    """(a, zss) at velocity v: bristle decay rate sigma0|v|/gF [1/s] and steady state v/a [m].

    ``zss = sign(v) gF / sigma0`` needs no division by a, so it is exact at v = 0.
    """
    r = jnp.abs(v) * c.inv_vs
    if isinstance(c.lam, int | float) and float(c.lam).is_integer() and c.lam >= 1:
        rl = jax.lax.integer_pow(r, int(c.lam))  # a static exponent: products, no exp/log
    else:
        rl = fr_mod._safe_pow(r, c.lam)
    g = c.Fc + c.dF * jnp.exp(-rl)
    a = c.sigma0 * jnp.abs(v) / jnp.maximum(g, 1e-12)
    return a, jnp.sign(v) * g * c.inv_sigma0


def _stage(y, v, P1, P2, z, a, xv, d, c: Coefficients):
    """(dv, dP1, dP2) at one RK stage; a is the bristle rate at this stage's v."""
    V1 = jnp.maximum(c.V01 + c.A1 * y, c.vmin)
    V2 = jnp.maximum(c.V02 - c.A2 * y, c.vmin)
    pos = xv >= 0
    R1 = safe_sqrt(jnp.where(pos, c.Ps - P1, P1 - c.Pr))
    R2 = safe_sqrt(jnp.where(pos, P2 - c.Pr, c.Ps - P2))
    leak = c.Ct * (P1 - P2)
    r = c.beta / (V1 * V2)  # one division for beta/V1 = r V2 and beta/V2 = r V1
    dP1 = r * V2 * (c.kq * xv * R1 - c.A1 * v - leak)
    dP2 = r * V1 * (-c.kq * xv * R2 + c.A2 * v + leak)
    Ff = c.sigma0 * z + c.sigma1 * (v - a * z) + c.sigma2 * v
    dv = (c.A1 * P1 - c.A2 * P2 - Ff - c.B * v - d) * c.inv_m
    return dv, dP1, dP2


def _step(s, us, t, d_extra, c: Coefficients):
    """One substep on the state tuple ``s = (y, v, P1, P2, z, xv)``; see :func:`substep`."""
    y0, v0, P10, P20, z0, xv0 = s
    h = c.h
    half = 0.5 * h
    du = xv0 - us
    xv_half = us + du * c.dec_half
    xv_full = us + du * c.dec_full
    d_0 = load_force(t, c.load) + d_extra
    d_half = load_force(t + half, c.load) + d_extra
    d_full = load_force(t + h, c.load) + d_extra

    def z_from(e, zss):
        return fr_mod.z_relax(z0, zss, e)

    a0, zss0 = _friction_at(v0, c)
    k1v, k1p1, k1p2 = _stage(y0, v0, P10, P20, z0, a0, xv0, d_0, c)
    e0 = jnp.expm1(-a0 * half)
    y2, v2, P12, P22 = y0 + half * v0, v0 + half * k1v, P10 + half * k1p1, P20 + half * k1p2
    z2 = z_from(e0, zss0)

    a2, zss2 = _friction_at(v2, c)
    k2v, k2p1, k2p2 = _stage(y2, v2, P12, P22, z2, a2, xv_half, d_half, c)
    e2 = jnp.expm1(-a2 * half)
    y3, v3, P13, P23 = y0 + half * v2, v0 + half * k2v, P10 + half * k2p1, P20 + half * k2p2
    z3 = z_from(e2, zss2)

    a3, zss3 = _friction_at(v3, c)
    k3v, k3p1, k3p2 = _stage(y3, v3, P13, P23, z3, a3, xv_half, d_half, c)
    e3f = jnp.expm1(-a3 * h)
    y4, v4, P14, P24 = y0 + h * v3, v0 + h * k3v, P10 + h * k3p1, P20 + h * k3p2
    z4 = z_from(e3f, zss3)

    a4, zss4 = _friction_at(v4, c)
    k4v, k4p1, k4p2 = _stage(y4, v4, P14, P24, z4, a4, xv_full, d_full, c)
    e4f = jnp.expm1(-a4 * h)

    h6 = h / 6.0
    y1 = y0 + h6 * (v0 + 2.0 * v2 + 2.0 * v3 + v4)
    v1 = v0 + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    P11 = jnp.clip(P10 + h6 * (k1p1 + 2.0 * k2p1 + 2.0 * k3p1 + k4p1), 0.0, c.Ps)
    P21 = jnp.clip(P20 + h6 * (k1p2 + 2.0 * k2p2 + 2.0 * k3p2 + k4p2), 0.0, c.Ps)
    # expm1(-2x) = e (e + 2) with e = expm1(-x): the full-step updates of v0 and v2 from their
    # half-step ones, without two more transcendentals
    e0f = e0 * (e0 + 2.0)
    e2f = e2 * (e2 + 2.0)
    dz = -(e0f * (zss0 - z0) + 2.0 * e2f * (zss2 - z0) + 2.0 * e3f * (zss3 - z0) + e4f * (zss4 - z0)) / 6.0
    z1 = jnp.clip(z0 + dz, -c.zb, c.zb)
    return (y1, v1, P11, P21, z1, xv_full)


def advance(x, us, t, d_extra, c: Coefficients, n: int):
    """``n`` substeps of ``c.h`` from state array x at time t with the command us held.

    The loop carries the six states as separate values, so that under vmap each is one
    contiguous (batch,) array and no stage reads a strided column of a (batch, 6) array.
    """
    dtype = jnp.result_type(x)

    def body(j, s):
        return _step(s, us, t + j.astype(dtype) * c.h, d_extra, c)

    s = jax.lax.fori_loop(0, n, body, tuple(x[i] for i in range(6)))
    return jnp.stack(s)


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
    return jnp.stack(_step(tuple(x[i] for i in range(6)), us, t, d_extra, coefficients(prm, m, h)))


def initial_state(prm: Params, dtype=None):
    """At rest at y0, both chambers at Ps/2, spool and bristles at zero."""
    p = prm.plant
    half = 0.5 * p.Ps
    zero = jnp.zeros_like(jnp.asarray(p.Ps, dtype=dtype))
    return jnp.stack([zero + p.y0, zero, zero + half, zero + half, zero, zero])
