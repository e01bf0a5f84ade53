"""Truth plant: valve-controlled cylinder with LuGre friction, and its fixed-step integrator.

State ``x = [y, v, P1, P2, z, xv]`` (m, m/s, Pa, Pa, m, V) as one array.

The substep integrator is classical RK4 on ``(y, v, P1, P2)``; the two fast states
are advanced by their exact solutions instead of by RK4 stages:

* the valve spool ``xv`` obeys ``tau_v dxv = us - xv`` with the command ``us`` held
  (zero-order hold), so ``xv(s) = us + (xv0 - us) exp(-s/tau_v)`` is exact at every
  stage time s, including tau_v -> 0;
* the bristle state ``z`` at stage i is the exact frozen-velocity solution
  (:func:`friction.z_relax`) driven by the velocity that RK4 uses as stage i's
  position increment (:func:`lugre_rk4`, the scheme for any mass with LuGre friction,
  which the LuGre behaviour tests drive with a unit mass), so the scheme equals RK4 when the bristle dynamics are slow
  and stays stable (z tends to its steady state) when sigma0|v|/gF times the step
  is large. The end-of-step z is the RK4-weighted mean of the four stage
  velocities' exact updates. Order: 4 for the mechanical/hydraulic states when z is
  slow; the z coupling is first order in ``a h`` only where ``a h`` is small.

Pressures are clipped to ``[0, Ps]`` (anti-cavitation and relief) after each substep
and in every RK stage state. The stage clip matters where a chamber cavitates for a
while (a chattering loop): its pressure then slides along 0, and stages that extrapolate
it below 0 put a force error of order h into every substep, so the clip after the step
alone converges at first order. With the stage clip the sliding chamber is at 0 in every
stage, and the error comes only from entering and leaving the rail (sweeps/monte_carlo.toml's
least-damped corners, BSC, float64 against 384 substeps: 16 to 35 um at 48 substeps with
the clip after the step alone, 0.09 to 0.6 um with it; benchmarks/RESULTS.md, session 33).
Square-root arguments are clipped at 0 with gradient-safe guards.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import friction as fr_mod
from .params import LoadParams, Params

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


def valve_roots(P1, P2, sign_pos, Ps, Pr):
    """(R1, R2) orifice pressure roots [sqrt(Pa)] for spool sign (True: xv >= 0)."""
    # select the argument, then take one root: half the square roots of selecting roots
    R1 = safe_sqrt(jnp.where(sign_pos, Ps - P1, P1 - Pr))
    R2 = safe_sqrt(jnp.where(sign_pos, P2 - Pr, Ps - P2))
    return R1, R2


def min_volume(V01, V02):
    """Floor of a chamber volume [m^3]: keeps beta/V finite if a run drives the piston to an end."""
    return 1e-3 * jnp.minimum(V01, V02)


def chamber_volumes(y, V01, V02, A1, A2, vmin):
    """V1 = V01 + A1 y, V2 = V02 - A2 y [m^3], floored at ``vmin``."""
    return jnp.maximum(V01 + A1 * y, vmin), jnp.maximum(V02 - A2 * y, vmin)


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
    lugre: fr_mod.LuGre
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
        V02=p.V02, vmin=min_volume(p.V01, p.V02), inv_m=1.0 / m, dec_half=dec_half,
        dec_full=_valve_decay(h, p.tau_v), lugre=fr_mod.lugre(fr, lam), load=prm.load,
    )


def _stage(y, v, P1, P2, z, a, xv, d, c: Coefficients):
    """(dy, dv, dP1, dP2) of MODEL.md section 1 at one RK stage; a is the bristle rate at this stage's v."""
    V1, V2 = chamber_volumes(y, c.V01, c.V02, c.A1, c.A2, c.vmin)
    R1, R2 = valve_roots(P1, P2, xv >= 0, c.Ps, c.Pr)
    leak = c.Ct * (P1 - P2)
    r = c.beta / (V1 * V2)  # one division for beta/V1 = r V2 and beta/V2 = r V1
    dP1 = r * V2 * (c.kq * xv * R1 - c.A1 * v - leak)
    dP2 = r * V1 * (-c.kq * xv * R2 + c.A2 * v + leak)
    dv = (c.A1 * P1 - c.A2 * P2 - fr_mod.force(v, z, a, c.lugre) - c.B * v - d) * c.inv_m
    return v, dv, dP1, dP2


def lugre_rk4(q0, z0, deriv, h, c: fr_mod.LuGre):
    """One step h of RK4 on the slow states ``q`` with the bristle state z advanced exactly.

    Args:
        q0: tuple of slow states at the step's start; ``q0[1]`` is the velocity the friction sees.
        z0: bristle state at the start.
        deriv: ``deriv(q, z, a, i) -> dq/dt`` at RK stage i (0: start, 1 and 2: midpoint,
            3: end) with z the stage's bristle state and a its rate (:func:`friction.bristle`).
            ``i`` is a traced int32 scalar: the four stages run as one loop.
        h: step [s].
        c: LuGre constants.

    Returns:
        (q1, z1): the slow states and the bristle state (clipped to its bound) after h.

    Stage i's z is the exact frozen-velocity update from z0 driven by the velocity RK4
    uses for stage i's position increment; the end-of-step z is the RK4-weighted mean of
    the four stage velocities' exact updates over the whole step.

    The stages are a rolled loop whose iteration i takes stage i - 1's derivative as its
    carried input, adds it into the RK4 sums and steps to stage i's state. Why: XLA's CPU
    backend emits every output of the substep as its own fusion, and copies a cheap
    producer into every fusion that consumes it. Written straight, each derivative was
    computed twice (for the next stage's state and for the RK4 sum) from the stage's
    roots and divisions: 914 vector operations per substep. A loop-carried value is
    stored once, so the loop computes each derivative once: 586 per substep. On the Monte
    Carlo's 2560-row float32 blocks a substep ran 1.3x to 1.5x faster on a 2-core AVX2
    machine (benchmarks/RESULTS.md, session 46). With every parameter but the mass shared
    by the rows, the gain is smaller (about 1.1x), and a similar stage loop measured so in
    session 2, on AVX-512, left the time unchanged. The sums are accumulated in the order the
    straight form adds them, so the scheme is the same to the rounding: in float64 the
    Monte Carlo's probe positions agree within 1e-7 um (median 2e-11 um), except on two PID
    probes that the accuracy check finds ill-conditioned (their own references at 128 and
    129 substeps differ by 172 and 202 um). The float32 bits are not the same, as for any
    change of XLA's fusions.
    """
    dtype = jnp.result_type(*q0, z0)
    half = 0.5 * h
    step_after = jnp.stack([jnp.asarray(x, dtype) for x in (half, half, h, h)])  # stage i to stage i + 1
    weight_before = jnp.asarray((0.0, 1.0, 2.0, 2.0), dtype)  # RK4 weight of stage i - 1 (none before 0)

    def stage(i, carry):
        k_prev, e_prev, zss_prev, acc, acc_z = carry
        w = weight_before[i]
        # expm1(-2x) = e (e + 2) with e = expm1(-x): the full-step updates of stages 0 and 1 from
        # their half-step ones, without two more transcendentals
        e_full = jnp.where((i == 1) | (i == 2), e_prev * (e_prev + 2.0), e_prev)
        acc = tuple(ai + w * ki for ai, ki in zip(acc, k_prev))
        acc_z = acc_z + w * e_full * (zss_prev - z0)
        s_prev = step_after[jnp.maximum(i - 1, 0)]  # at i = 0 k_prev is 0: q is q0, z is z0
        q = tuple(qi + s_prev * ki for qi, ki in zip(q0, k_prev))
        a, zss = fr_mod.bristle(q[1], c)
        k = deriv(q, fr_mod.z_relax(z0, zss_prev, e_prev), a, i)
        return k, jnp.expm1(-a * step_after[i]), zss, acc, acc_z

    zero = tuple(jnp.zeros_like(qi, dtype) for qi in q0)
    zz = jnp.zeros_like(z0, dtype)
    k4, e4, zss4, acc, acc_z = jax.lax.fori_loop(0, 4, stage, (zero, zz, z0 + zz, zero, zz))
    h6 = h / 6.0
    q1 = tuple(qi + h6 * (ai + ki) for qi, ai, ki in zip(q0, acc, k4))
    dz = -(acc_z + e4 * (zss4 - z0)) / 6.0
    return q1, jnp.clip(z0 + dz, -c.zb, c.zb)


def _step(s, us, t, d_extra, c: Coefficients):
    """One substep on the state tuple ``s = (y, v, P1, P2, z, xv)``; see :func:`substep`."""
    y0, v0, P10, P20, z0, xv0 = s
    h = c.h
    half = 0.5 * h
    du = xv0 - us
    xv_half = us + du * c.dec_half
    xv_full = us + du * c.dec_full
    d_half = load_force(t + half, c.load) + d_extra
    # spool and load at the stage times 0, h/2, h/2, h (the spool by its exact solution). An ideal
    # valve (or one so fast that exp(-h/tau_v) underflows) is at the held command for every s > 0:
    # its start value xv0 belongs to the previous command and must not enter the first stage.
    xv_first = jnp.where(c.dec_full > 0, xv0, us)
    d_start, d_end = load_force(t, c.load) + d_extra, load_force(t + h, c.load) + d_extra

    def deriv(q, z, a, i):
        y, v, P1, P2 = q
        inner = i > 0  # the start state is inside already (clipped after the last substep)
        P1 = jnp.where(inner, jnp.clip(P1, 0.0, c.Ps), P1)
        P2 = jnp.where(inner, jnp.clip(P2, 0.0, c.Ps), P2)
        xv = jnp.where(i == 0, xv_first, jnp.where(i == 3, xv_full, xv_half))
        d = jnp.where(i == 0, d_start, jnp.where(i == 3, d_end, d_half))
        return _stage(y, v, P1, P2, z, a, xv, d, c)

    (y1, v1, P11, P21), z1 = lugre_rk4((y0, v0, P10, P20), z0, deriv, h, c.lugre)
    return (y1, v1, jnp.clip(P11, 0.0, c.Ps), jnp.clip(P21, 0.0, c.Ps), z1, xv_full)


def _advance(x, us, t, d_extra, c: Coefficients, n):
    dtype = jnp.result_type(x)

    def body(j, s):
        return _step(s, us, t + j.astype(dtype) * c.h, d_extra, c)

    s = jax.lax.fori_loop(0, n, body, tuple(x[i] for i in range(6)))
    return jnp.stack(s)


@functools.partial(jax.custom_jvp, nondiff_argnums=(5,))
def _advance_runtime(x, us, t, d_extra, c, n, trip):
    return _advance(x, us, t, d_extra, c, trip)


@_advance_runtime.defjvp
def _advance_runtime_jvp(n, primals, tangents):
    return jax.jvp(lambda *a: _advance(*a, n), primals[:5], tangents[:5])


def advance(x, us, t, d_extra, c: Coefficients, n: int, trip=None):
    """``n`` substeps of ``c.h`` from state array x at time t with the command us held.

    The loop carries the six states as separate values, so that under vmap each is one
    contiguous (batch,) array and no stage reads a strided column of a (batch, 6) array.

    ``trip``: optionally, an int32 equal to ``n`` that XLA cannot fold to a constant (the
    engine derives it from its sample counter). The loop then runs on it. XLA inlines a
    loop it knows to run once, and that inlined substep, fused into the rest of the control
    sample, ran 2x slower than the same substep kept in its own loop (closed loop, one
    substep; benchmarks/RESULTS.md). A loop on a runtime trip count is not
    reverse-differentiable, so every derivative is taken through the same substeps on the
    static loop (a JVP rule). The wrapper costs about 15 % at 2 or more substeps, where XLA
    keeps the loop anyway, so pass ``trip`` for ``n == 1`` only.
    """
    if trip is None:
        return _advance(x, us, t, d_extra, c, n)
    return _advance_runtime(x, us, t, d_extra, c, n, trip)


def advance_runtime(x, us, t, d_extra, c: Coefficients, n):
    """:func:`advance` with the count ``n`` a runtime int32: any count, one compiled loop.

    Forward mode only (a loop on a runtime trip count has no reverse-mode derivative).
    """
    return _advance(x, us, t, d_extra, c, n)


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


def tracking_state(ref, t, prm: Params, m):
    """The plant state that follows the reference exactly at time t, quasi-statically.

    ``ref = [x1d, dx1d, ddx1d, ...]``. Position and velocity are the reference's; the bristles
    are at their steady state; the chambers carry the force of MODEL.md section 1's momentum
    balance, ``A1 P1 - A2 P2 = m ddx1d + B dx1d + Ff_ss(dx1d) + d(t)``, split so that the
    two orifices pass the piston's flows (``R1 / R2 = A1 / A2``, compressibility and leakage
    neglected in the split); the spool passes chamber 1's flow including leakage. An
    operating point for a frozen-time linearisation (:mod:`ehss_jax.stability`), not an
    equilibrium: a reference that moves has none.

    Args:
        ref: reference and its derivatives (at least 3 entries).
        t: time [s] (for the deterministic load).
        prm: truth parameters.
        m: moving mass actually present [kg].

    Returns:
        state array (6,) ``[y, v, P1, P2, z, xv]``.
    """
    p, c = prm.plant, fr_mod.lugre(prm.friction)
    y, v, a = ref[0], ref[1], ref[2]
    _, z = fr_mod.bristle(v, c)
    F = m * a + p.B * v + fr_mod.steady_state_force(v, c) + load_force(t, prm.load)
    r2 = (p.A1 / p.A2) ** 2
    pos = v >= 0
    # xv >= 0: Ps - P1 = r2 (P2 - Pr); xv < 0: P1 - Pr = r2 (Ps - P2); both are
    # P1 = hi - r2 (P2 - lo) with (hi, lo) the rails chamber 1 and 2 drain to; and F = A1 P1 - A2 P2
    hi, lo = jnp.where(pos, p.Ps, p.Pr), jnp.where(pos, p.Pr, p.Ps)
    P2 = (p.A1 * (hi + r2 * lo) - F) / (p.A1 * r2 + p.A2)
    P2 = jnp.clip(P2, 0.0, p.Ps)
    P1 = jnp.clip(hi - r2 * (P2 - lo), 0.0, p.Ps)  # the same line for both spool signs
    R1, _ = valve_roots(P1, P2, pos, p.Ps, p.Pr)
    flow = p.A1 * v + p.Ct * (P1 - P2)
    floor = 1e-3 * jnp.sqrt(p.Ps)
    xv = jnp.clip(flow / (p.kq * jnp.maximum(R1, floor)), -p.umax, p.umax)
    return jnp.stack([y, v, P1, P2, z, xv])


def initial_state(prm: Params, dtype=None):
    """At rest at y0, both chambers at Ps/2, spool and bristles at zero."""
    p = prm.plant
    half = 0.5 * p.Ps
    zero = jnp.zeros_like(jnp.asarray(p.Ps, dtype=dtype))
    return jnp.stack([zero + p.y0, zero, zero + half, zero + half, zero, zero])
