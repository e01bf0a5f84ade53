"""LuGre friction against its known behaviour (Canudas de Wit et al. 1995).

Parameters are those of the paper's Table I (unit mass)::

    sigma0 = 1e5 N/m, sigma1 = sqrt(1e5) N s/m, sigma2 = 0.4 N s/m,
    Fc = 1 N, Fs = 1.5 N, vs = 1e-3 m/s, lam = 2.

Checked behaviours:

1. the steady-state (Stribeck) curve, reached by the engine's own frozen-velocity
   bristle update, against the analytic curve and its known shape;
2. the bristle bound and the exactness/stability of the engine's frozen-velocity
   update (``friction.bristle`` + ``friction.z_relax``; random velocity histories,
   stiffness up to 1e8 N/m, a*h up to ~1e9);
3. presliding: below Fc the mass behaves like a (hysteretic) spring of stiffness
   ~sigma0, following the analytic quasi-static LuGre branches;
4. stick-slip of a unit mass pulled through a spring (paper Fig. 5), integrated
   by the engine's own substep scheme (``plant.lugre_rk4``) and cross-checked against
   scipy Radau;
5. frictional lag (paper Fig. 4): a force/velocity hysteresis loop whose area grows
   with frequency, collapsing onto the Stribeck curve at low frequency.

The friction, the bristle update and the integrator under test are the engine's own
functions (the ones the plant's substep calls); every reference value is computed here
in numpy/scipy/decimal from the model equations, not taken from ``ehss_jax``.
"""

from __future__ import annotations

import decimal
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from ehss_jax.model import friction as fm
from ehss_jax.model import plant as pm
from ehss_jax.model.params import FrictionParams

# ---------------------------------------------------------------------------
# Paper parameters and an independent numpy model
# ---------------------------------------------------------------------------

S0, S1, S2 = 1e5, math.sqrt(1e5), 0.4
FC, FS, VS, LAM = 1.0, 1.5, 1e-3, 2.0
FR = FrictionParams(sigma0=S0, sigma1=S1, sigma2=S2, Fc=FC, Fs=FS, vs=VS, lam=LAM)
FR_STIFF = FR._replace(sigma0=1e8)  # 1000x stiffer bristles (the engine's design range)
LG = fm.lugre(FR)
EPS = np.finfo(np.float64).eps


def g_np(v, Fc=FC, Fs=FS, vs=VS, lam=LAM):
    """Stribeck function gF(v) written from the paper."""
    return Fc + (Fs - Fc) * np.exp(-((np.abs(v) / vs) ** lam))


def fss_np(v):
    """Analytic steady-state friction Fss(v) = gF(v) sign(v) + sigma2 v."""
    v = np.asarray(v, dtype=float)
    return g_np(v) * np.sign(v) + S2 * v


# ---------------------------------------------------------------------------
# 1. Steady-state Stribeck curve
# ---------------------------------------------------------------------------

H_SS = 1e-3  # the engine's typical step; the bristle update is exact for frozen v at any step
N_SS = 60_000  # 60 s: a*T >= 40 even at v = 1e-5 (a = sigma0 |v| / gF ~ 0.67 1/s)


@jax.jit
def _steady_state_by_stepping(v):
    """Repeated engine bristle updates with the velocity frozen, from z = 0."""
    a, zss = fm.bristle(v, LG)
    e = jnp.expm1(-a * H_SS)

    def body(z, _):
        return fm.z_relax(z, zss, e), None

    z, _ = lax.scan(body, jnp.zeros_like(v), None, length=N_SS)
    return z, fm.force(v, z, a, LG), v - a * z


def _steady_force(v):
    z, f, dz = _steady_state_by_stepping(jnp.asarray(v, dtype=jnp.float64))
    return np.asarray(z), np.asarray(f), np.asarray(dz)


def test_stribeck_curve_from_bristle_dynamics_matches_analytic():
    vpos = np.logspace(-5, 0, 41)
    v = np.concatenate([vpos, -vpos])
    z, f, dz = _steady_force(v)
    ref = fss_np(v)
    # steady state really reached: the bristle rate of change is negligible
    assert np.all(np.abs(dz) <= 1e-10 * np.abs(v))
    # the bristle deflection at steady state is gF(v) sign(v) / sigma0
    np.testing.assert_allclose(z, g_np(v) * np.sign(v) / S0, rtol=1e-10, atol=0)
    # the total dynamic force equals the analytic Stribeck curve
    np.testing.assert_allclose(f, ref, rtol=1e-10, atol=0)
    # odd symmetry
    np.testing.assert_allclose(f[41:], -f[:41], rtol=1e-13, atol=0)
    # the engine's closed-form steady_state_force agrees as well
    np.testing.assert_allclose(np.asarray(fm.steady_state_force(jnp.asarray(v), LG)), ref, rtol=1e-13, atol=0)
    np.testing.assert_allclose(np.asarray(fm.stribeck(jnp.asarray(v), LG)), g_np(v), rtol=1e-13, atol=0)
    # a few values by hand: at v = vs the exponent is -1 whatever lam is; at 2 vs it is -4 (lam = 2)
    pts = np.array([VS, 2 * VS, -2 * VS])
    _, fp, _ = _steady_force(pts)
    np.testing.assert_allclose(
        fp,
        [1 + 0.5 * math.exp(-1) + 0.4e-3, 1 + 0.5 * math.exp(-4) + 0.8e-3, -(1 + 0.5 * math.exp(-4) + 0.8e-3)],
        rtol=1e-10,
    )


def test_stribeck_curve_shape():
    # v -> 0+: the force tends to the static force Fs (breakaway level)
    _, f0, _ = _steady_force(np.array([1e-5, -1e-5]))
    assert abs(f0[0] - FS) < 1e-4 and abs(f0[1] + FS) < 1e-4

    # the Stribeck dip: monotone decrease from Fs, minimum a few vs, then viscous rise
    v = np.linspace(0.2 * VS, 10 * VS, 197)
    _, f, _ = _steady_force(v)
    k = int(np.argmin(f))
    # analytic minimum of gF(v) + sigma2 v: d/dv = -(Fs-Fc) 2 v/vs^2 exp(-(v/vs)^2) + sigma2 = 0
    vmin = brentq(lambda u: -(FS - FC) * 2 * u / VS**2 * math.exp(-((u / VS) ** 2)) + S2, 1.5 * VS, 6 * VS)
    assert 2 * VS < vmin < 4 * VS  # ~2.99 vs with the paper's numbers
    assert abs(v[k] - vmin) <= (v[1] - v[0])
    assert FC < f[k] < FC + 0.01 * (FS - FC) + S2 * 4 * VS
    assert np.all(np.diff(f[: k - 1]) < 0)  # falling branch (negative damping region)
    assert np.all(np.diff(f[k + 2 :]) > 0)  # rising viscous branch
    # a strong drop: the curve falls from ~Fs to ~Fc over a few vs
    assert f[0] - f[k] > 0.9 * (FS - FC)

    # high velocity: Coulomb plus viscous, slope sigma2
    _, fh, _ = _steady_force(np.array([0.1, 0.5, 1.0]))
    np.testing.assert_allclose(fh, FC + S2 * np.array([0.1, 0.5, 1.0]), rtol=1e-12)
    np.testing.assert_allclose((fh[2] - fh[0]) / 0.9, S2, rtol=1e-10)


# ---------------------------------------------------------------------------
# 2. Bristle bound, exact exponential update
# ---------------------------------------------------------------------------


def _random_history(rng, n_hist, n_steps):
    mag = 10.0 ** rng.uniform(-9, 1, size=(n_steps, n_hist))
    sign = rng.choice([-1.0, 1.0], size=(n_steps, n_hist))
    v = mag * sign
    v[rng.uniform(size=v.shape) < 0.05] = 0.0
    # runs of constant velocity (they drive z all the way to its bound)
    hold = rng.uniform(size=v.shape) < 0.5
    for k in range(1, n_steps):
        v[k] = np.where(hold[k], v[k - 1], v[k])
    h = 10.0 ** rng.uniform(-7, 0, size=(n_steps, n_hist))
    return v, h


def _z_update(z0, v, s, c):
    """The engine's frozen-velocity bristle update over a time s (its two functions); also returns a."""
    a, zss = fm.bristle(v, c)
    return fm.z_relax(z0, zss, jnp.expm1(-a * s)), a


@jax.jit
def _run_history(z0, v, h, c):
    def body(z, vh):
        vk, hk = vh
        z1, a = _z_update(z, vk, hk, c)
        return z1, (z1, a * hk, fm.stribeck(vk, c))

    _, (z, ah, g) = lax.scan(body, z0, (v, h))
    return z, ah, g


@pytest.mark.parametrize("fr", [FR, FR_STIFF], ids=["table1", "sigma0=1e8"])
@pytest.mark.parametrize("lam", [None, 2.0], ids=["lam traced", "lam compiled in"])
def test_plant_bristle_pieces_are_the_exact_frozen_velocity_solution(fr, lam):
    """The plant's in-loop rate, steady state and relaxation (friction.bristle, friction.z_relax)
    against numpy: a = sigma0 |v| / g(v) and z(s) = v/a + (z0 - v/a) exp(-a s), a s up to ~1e9."""
    from ehss_jax.model.params import Params

    rng = np.random.default_rng(7)
    n = 4000
    v = 10.0 ** rng.uniform(-9, 0, n) * rng.choice([-1.0, 1.0], n)
    v[:50] = 0.0
    s = 10.0 ** rng.uniform(-7, -2, n)
    zb = max(fr.Fs, fr.Fc) / fr.sigma0
    z0 = rng.uniform(-zb, zb, n)
    c = pm.coefficients(Params(friction=fr), 1.0, 1e-4, lam=lam)
    a, zss = (np.asarray(x) for x in fm.bristle(jnp.asarray(v), c.lugre))
    z = np.asarray(fm.z_relax(jnp.asarray(z0), jnp.asarray(zss), jnp.expm1(-jnp.asarray(a) * jnp.asarray(s))))

    g = g_np(v, Fc=fr.Fc, Fs=fr.Fs, vs=fr.vs, lam=fr.lam)
    a_ref = fr.sigma0 * np.abs(v) / g
    np.testing.assert_allclose(a, a_ref, rtol=1e-13, atol=0)
    moving = v != 0
    np.testing.assert_allclose(zss[moving], v[moving] / a_ref[moving], rtol=1e-13, atol=0)
    assert np.all(zss[~moving] == 0.0)
    zss_ref = np.where(moving, v / np.where(moving, a_ref, 1.0), 0.0)
    z_ref = zss_ref + (z0 - zss_ref) * np.exp(-a_ref * s)
    np.testing.assert_allclose(z, z_ref, rtol=0, atol=1e-12 * zb)
    assert np.all(z[~moving] == z0[~moving])  # no motion, no relaxation


@pytest.mark.parametrize("fr", [FR, FR_STIFF], ids=["table1", "sigma0=1e8"])
def test_bristle_bound_random_histories(fr):
    rng = np.random.default_rng(12345)
    n_hist, n_steps = 64, 3000
    zb = max(fr.Fs, fr.Fc) / fr.sigma0
    assert float(fm.z_bound(fr)) == pytest.approx(zb, rel=1e-15)
    v, h = _random_history(rng, n_hist, n_steps)
    z0 = rng.uniform(-1, 1, size=n_hist) * zb
    z0[:4] = [zb, -zb, 0.0, 0.999 * zb]
    z, ah, g = (np.asarray(a) for a in _run_history(jnp.asarray(z0), jnp.asarray(v), jnp.asarray(h), fm.lugre(fr)))
    # the histories are genuinely stiff: explicit Euler would have diverged
    assert ah.max() > 1e4 and np.mean(ah > 2.0) > 0.2
    assert np.all(np.isfinite(z))
    # never outside the bristle bound Fs/sigma0
    assert np.max(np.abs(z)) <= zb * (1 + 8 * EPS)
    # and the bound is actually approached (z saturates under sustained sliding)
    assert np.max(np.abs(z)) > 0.99 * zb
    # the sharper per-step property: |z_{k+1}| <= max(|z_k|, gF(v_k)/sigma0)
    zprev = np.vstack([z0[None, :], z[:-1]])
    lim = np.maximum(np.abs(zprev), g / fr.sigma0)
    assert np.all(np.abs(z) <= lim * (1 + 8 * EPS))


def _closed_form_decimal(z0, v, a, h):
    """z_ss + (z0 - z_ss) exp(-a h), z_ss = v/a, in 50-digit decimal (exact-ish)."""
    ctx = decimal.Context(prec=50)
    D = ctx.create_decimal_from_float
    out = np.empty(len(z0))
    for i in range(len(z0)):
        zi, vi, ai, hi = D(float(z0[i])), D(float(v[i])), D(float(a[i])), D(float(h[i]))
        if ai == 0:
            out[i] = float(ctx.add(zi, ctx.multiply(vi, hi)))
        else:
            zss = ctx.divide(vi, ai)
            e = ctx.exp(ctx.minus(ctx.multiply(ai, hi)))
            out[i] = float(ctx.add(zss, ctx.multiply(ctx.subtract(zi, zss), e)))
    return out


@pytest.mark.parametrize("fr", [FR, FR_STIFF], ids=["table1", "sigma0=1e8"])
def test_bristle_update_equals_closed_form_exponential(fr):
    rng = np.random.default_rng(7)
    n = 1500
    v = rng.choice([-1.0, 1.0], size=n) * 10.0 ** rng.uniform(-10, 1, size=n)
    v[:20] = 0.0
    h = 10.0 ** rng.uniform(-8, 1, size=n)
    zb = fr.Fs / fr.sigma0
    z0 = rng.uniform(-3, 3, size=n) * zb  # also outside the bound: the formula is general
    c = fm.lugre(fr)
    a = np.asarray(fm.bristle(jnp.asarray(v), c)[0])
    np.testing.assert_allclose(a, fr.sigma0 * np.abs(v) / g_np(v, fr.Fc, fr.Fs, fr.vs, fr.lam), rtol=1e-14)
    got = np.asarray(jax.jit(_z_update)(jnp.asarray(z0), jnp.asarray(v), jnp.asarray(h), c)[0])
    ref = _closed_form_decimal(z0, v, a, h)
    # scale of the result: the start plus the distance the exact solution can travel
    with np.errstate(divide="ignore"):
        travel = np.where(a > 0, np.minimum(np.abs(v) * h, np.abs(v) / np.where(a > 0, a, 1.0)), np.abs(v) * h)
    scale = np.abs(z0) + travel
    err = np.abs(got - ref)
    assert np.all(err <= 1e-13 * scale), float(np.max(err / scale))
    ah = a * h
    assert ah.min() < 1e-10 and ah.max() > 1e6  # both the Euler-like and the stiff limits are covered


@pytest.mark.parametrize("fr", [FR, FR_STIFF], ids=["table1", "sigma0=1e8"])
def test_bristle_update_stiff_limit_is_steady_state(fr):
    c = fm.lugre(fr)
    v = np.array([1e-4, -1e-3, 0.02, -0.5, 3.0])
    z0 = np.array([1.0, -1.0, 0.3, -0.9, 0.0]) * fr.Fs / fr.sigma0
    a = np.asarray(fm.bristle(jnp.asarray(v), c)[0])
    for ahv in (60.0, 1e3, 1e9):
        h = ahv / a
        got, ag = _z_update(jnp.asarray(z0), jnp.asarray(v), jnp.asarray(h), c)
        got = np.asarray(got)
        zss = np.sign(v) * g_np(v, fr.Fc, fr.Fs, fr.vs, fr.lam) / fr.sigma0  # = v / a
        np.testing.assert_allclose(got, zss, rtol=1e-13, atol=4 * EPS * np.max(np.abs(z0)))
        # and the friction force there is the Stribeck value
        f = np.asarray(fm.force(jnp.asarray(v), jnp.asarray(got), ag, c))
        np.testing.assert_allclose(f, np.sign(v) * g_np(v, fr.Fc, fr.Fs, fr.vs, fr.lam) + fr.sigma2 * v, rtol=1e-9)


def test_bristle_update_gradients_are_finite_and_right_away_from_rest():
    """Gradients of the engine's bristle update through v = 0 (|v|, sign and the Stribeck power)
    are finite; away from rest they equal central differences of the closed form."""
    h = 1e-3

    def zend(v, z0):
        return _z_update(z0, v, h, LG)[0]

    gv, gz = jax.grad(zend, argnums=(0, 1))(0.0, 0.0)
    assert np.isfinite(float(gv)) and np.isfinite(float(gz))
    assert float(gz) == pytest.approx(1.0, rel=1e-12)  # no decay at v = 0
    # (at v = 0 exactly, autodiff of the product e * zss gives dz/dv = 0 rather than the true h:
    # both factors vanish there; measure zero, so only finiteness is asserted at rest)
    gs = jax.grad(lambda v: fm.stribeck(v, LG))(0.0)
    assert np.isfinite(float(gs))

    def closed(v, z0):
        a = S0 * abs(v) / g_np(v)
        zss = v / a
        return zss + (z0 - zss) * math.exp(-a * h)

    for v, z0 in ((1e-6, 0.0), (-3e-5, 2e-6), (2e-3, -1e-5), (0.3, 1e-5)):
        gv, gz = (float(x) for x in jax.grad(zend, argnums=(0, 1))(v, z0))
        dv = 1e-6 * abs(v)
        np.testing.assert_allclose(gv, (closed(v + dv, z0) - closed(v - dv, z0)) / (2 * dv), rtol=1e-6)
        np.testing.assert_allclose(gz, (closed(v, z0 + 1e-9) - closed(v, z0 - 1e-9)) / 2e-9, rtol=1e-6, atol=1e-12)


# ---------------------------------------------------------------------------
# A unit mass with LuGre friction, integrated by the plant's own scheme (plant.lugre_rk4:
# RK4 on [x, v]; z at each stage from the exact frozen-velocity update driven by the
# velocity RK4 uses for that stage's position increment)
# ---------------------------------------------------------------------------


def _mass_substep(q0, z0, t, h, ext, c):
    """One step of m=1: x' = v, v' = ext(t, x) - Ff(v, z), by the engine's own scheme."""
    times = jnp.asarray((0.0, 0.5 * h, 0.5 * h, h))  # i is traced: the scheme loops over its stages

    def deriv(q, z, a, i):
        return (q[1], ext(t + times[i], q[0]) - fm.force(q[1], z, a, c))

    return pm.lugre_rk4(q0, z0, deriv, h, c)


def _sim_jax(ext, h, n, fr=FR):
    """Trajectory [x, v, z] at t = h, 2h, ..., n h from rest with z = 0 (traceable)."""
    c = fm.lugre(fr)

    def body(carry, k):
        q, z = carry
        q1, z1 = _mass_substep(q, z, k * h, h, ext, c)
        return (q1, z1), jnp.stack([q1[0], q1[1], z1])

    zero = jnp.asarray(0.0)
    _, tr = lax.scan(body, ((zero, zero), zero), jnp.arange(n))
    return tr


# ---------------------------------------------------------------------------
# 3. Presliding: spring-like behaviour below the Coulomb force
# ---------------------------------------------------------------------------

FMAX = 0.5 * FC
T_RAMP = 10.0  # slow enough that sigma1*dz, sigma2*v and m*a are < 0.5 % of the force
H_PRE = 1e-3


def _f_pulse(t):
    """Smooth load/unload 0 -> FMAX -> 0 over T_RAMP, then zero."""
    s = jnp.clip(t / T_RAMP, 0.0, 1.0)
    return FMAX * jnp.sin(jnp.pi * s) ** 2


def _f_cycle(t):
    """Symmetric force cycles +-FMAX with period T_RAMP."""
    return FMAX * jnp.sin(2 * jnp.pi * t / T_RAMP)


def _x_loading(F, x_start=0.0, F_start=0.0):
    """Quasi-static LuGre branch for increasing force (v > 0, gF = Fs, z = F/sigma0).

    dz/dx = 1 - sigma0 z / Fs  =>  x = x_start + (Fs/sigma0) ln((Fs - F_start)/(Fs - F)).
    """
    return x_start + FS / S0 * np.log((FS - F_start) / (FS - F))


def _x_unloading(F, x_start, F_start):
    """Quasi-static branch for decreasing force (v < 0): dz/dx = 1 + sigma0 z / Fs."""
    return x_start - FS / S0 * np.log((FS + F_start) / (FS + F))


@pytest.fixture(scope="module")
def presliding_pulse():
    n = int(round(1.5 * T_RAMP / H_PRE))
    tr = np.asarray(jax.jit(lambda: _sim_jax(lambda t, x: _f_pulse(t), H_PRE, n))())
    t = np.arange(1, n + 1) * H_PRE
    return t, tr


def test_presliding_spring_like(presliding_pulse):
    t, tr = presliding_pulse
    x, v, z = tr.T
    F = np.asarray(_f_pulse(jnp.asarray(t)))
    # microscopic motion only: no gross sliding below Fc
    assert np.max(np.abs(v)) < 0.01 * VS
    assert np.max(np.abs(x)) < 2 * FS / S0
    # at the peak the displacement is of order F/sigma0: a spring of stiffness ~sigma0
    k_pk = int(np.argmax(F))
    x_pk = x[k_pk]
    assert 0.8 * FMAX / S0 < x_pk < 1.4 * FMAX / S0
    # for small forces the stiffness is sigma0 itself
    early = (F > 0.005 * FC) & (F < 0.02 * FC) & (t < 0.5 * T_RAMP)
    np.testing.assert_allclose(x[early], F[early] / S0, rtol=0.03)
    # quasi-static equilibrium: the bristles carry the applied force
    np.testing.assert_allclose(S0 * z[k_pk], FMAX, rtol=2e-3)
    # the loading branch follows the analytic LuGre presliding curve
    load = (t > 0.05 * T_RAMP) & (t < 0.5 * T_RAMP)
    np.testing.assert_allclose(x[load], _x_loading(F[load]), rtol=0, atol=0.01 * x_pk)
    np.testing.assert_allclose(x_pk, _x_loading(FMAX), rtol=5e-3)
    # the unloading branch is a different curve (hysteresis) and also analytic
    unl = (t > 0.5 * T_RAMP) & (t < 0.95 * T_RAMP)
    x_unl_ref = _x_unloading(F[unl], _x_loading(FMAX), FMAX)
    np.testing.assert_allclose(x[unl], x_unl_ref, rtol=0, atol=0.01 * x_pk)
    assert np.min(x_unl_ref - _x_loading(F[unl])) > 0  # the reference branches differ ...
    gap = x[unl] - np.interp(F[unl], F[load], x[load])
    # ... and so do the simulated ones: unloading lies above loading, the gap opening
    # from 0 at the peak to the residual displacement as the force returns to 0
    assert np.all(gap > -1e-3 * x_pk)
    assert gap[-1] > 0.25 * x_pk
    # after the force is removed the mass returns close to the origin: a small permanent
    # presliding displacement (Fs/sigma0) ln(Fs^2/(Fs^2 - Fmax^2)) ~ 1.77e-6 m remains
    x_res_ref = FS / S0 * math.log(FS**2 / (FS**2 - FMAX**2))
    x_end = x[-1]
    assert abs(v[-1]) < 1e-9
    assert x_end == pytest.approx(x_res_ref, rel=0.02)
    assert x_end < 0.35 * x_pk
    # with no force, the bristles relax to (almost) zero load
    assert abs(S0 * z[-1]) < 1e-3 * FMAX


def test_presliding_hysteresis_loop_closes():
    n = int(round(3 * T_RAMP / H_PRE))
    tr = np.asarray(jax.jit(lambda: _sim_jax(lambda t, x: _f_cycle(t), H_PRE, n))())
    t = np.arange(1, n + 1) * H_PRE
    x = tr[:, 0]
    per = int(round(T_RAMP / H_PRE))
    # periodic after the first cycle (loop closes on itself)
    np.testing.assert_allclose(x[2 * per - 1 :], x[per - 1 : 2 * per], rtol=0, atol=1e-3 * FMAX / S0)
    # the loop's position offset depends on the virgin loading (no drift, no recentring);
    # its peak-to-peak size is analytic: (Fs/sigma0) ln((Fs+Fm)/(Fs-Fm)) (= 1.04e-5 m),
    # i.e. a secant stiffness 2 Fm / ptp ~ 0.96 sigma0
    last = slice(2 * per - 1, 3 * per)
    ptp_ref = FS / S0 * math.log((FS + FMAX) / (FS - FMAX))
    assert np.ptp(x[last]) == pytest.approx(ptp_ref, rel=5e-3)
    assert 2 * FMAX / np.ptp(x[last]) == pytest.approx(S0, rel=0.1)
    # hysteresis: at F = 0 the displacement differs between the two crossings
    F = np.asarray(_f_cycle(jnp.asarray(t)))
    i_up = 2 * per - 1 + per  # F crosses 0 upwards (end of the third cycle)
    i_dn = 2 * per - 1 + per // 2  # F crosses 0 downwards
    assert abs(F[i_up]) < 1e-9 and abs(F[i_dn]) < 1e-9
    # coming down from +Fm the mass is still displaced forward relative to coming up
    # from -Fm: width (Fs/sigma0) [ln((Fs+Fm)/(Fs-Fm)) - 2 ln((Fs+Fm)/Fs)] ~ 1.77e-6 m
    width_ref = FS / S0 * (math.log((FS + FMAX) / (FS - FMAX)) - 2 * math.log((FS + FMAX) / FS))
    assert x[i_dn] - x[i_up] == pytest.approx(width_ref, rel=0.02)
    assert width_ref > 0.15 * ptp_ref


# ---------------------------------------------------------------------------
# 4. Stick-slip: unit mass pulled through a spring (paper Fig. 5)
# ---------------------------------------------------------------------------

K_SPRING = 2.0  # N/m
V_DRIVE = 0.1  # m/s
T_SS = 30.0
H_SS_MECH = 5e-4


def _spring_force(t, x):
    return K_SPRING * (V_DRIVE * t - x)


def _rhs_np(t, y):
    x, v, z = y
    g = FC + (FS - FC) * math.exp(-((v / VS) ** 2))
    dz = v - S0 * abs(v) * z / g
    return [v, K_SPRING * (V_DRIVE * t - x) - (S0 * z + S1 * dz + S2 * v), dz]


def _jac_np(t, y):
    x, v, z = y
    e = math.exp(-((v / VS) ** 2))
    g = FC + (FS - FC) * e
    dg = (FS - FC) * e * (-2.0 * v / VS**2)
    a = S0 * abs(v) / g
    sg = math.copysign(1.0, v) if v != 0 else 0.0
    da = S0 * sg / g - S0 * abs(v) * dg / g**2
    ddz_dv, ddz_dz = 1.0 - da * z, -a
    return [[0.0, 1.0, 0.0], [-K_SPRING, -(S1 * ddz_dv + S2), -(S0 + S1 * ddz_dz)], [0.0, ddz_dv, ddz_dz]]


@pytest.fixture(scope="module")
def stick_slip():
    n = int(round(T_SS / H_SS_MECH))
    tr = np.asarray(jax.jit(lambda: _sim_jax(_spring_force, H_SS_MECH, n))())
    t = np.arange(1, n + 1) * H_SS_MECH
    sol = solve_ivp(
        _rhs_np, (0.0, T_SS), [0.0, 0.0, 0.0], method="Radau", rtol=1e-10,
        atol=[1e-12, 1e-12, 1e-15], jac=_jac_np, dense_output=True,
    )
    assert sol.success
    return t, tr, sol


def test_stick_slip_limit_cycle(stick_slip):
    t, tr, _ = stick_slip
    x, v, z = tr.T
    fs = _spring_force(t, x)
    stick = np.abs(v) < VS
    onsets = np.where(stick[:-1] & ~stick[1:])[0] + 1  # stick -> slip
    ends = np.where(~stick[:-1] & stick[1:])[0] + 1  # slip -> stick
    assert len(onsets) >= 4, "expected repeated stick-slip in 30 s"
    # periodic: equal periods after the first breakaway
    periods = np.diff(t[onsets])
    assert periods.min() > 2.0  # genuine cycles, not numerical chatter
    np.testing.assert_allclose(periods, periods.mean(), rtol=1e-3)
    P = periods.mean()
    # the mass follows the spring end on average
    k0, k1 = onsets[1], onsets[2]
    assert (x[k1] - x[k0]) / (t[k1] - t[k0]) == pytest.approx(V_DRIVE, rel=1e-3)
    # breakaway: the spring force peaks near the static force Fs every cycle
    peaks = np.array([fs[a:b].max() for a, b in zip(onsets[:-1], onsets[1:])])
    assert np.all(np.abs(peaks - FS) < 0.05 * FS)
    np.testing.assert_allclose(peaks, peaks.mean(), rtol=1e-4)
    # slip onset happens close to Fs and well above Fc
    assert np.all(np.abs(fs[onsets] - FS) < 0.05 * FS)
    # each cycle: a significant sticking fraction, during which the mass barely moves
    for a, b in zip(onsets[:-1], onsets[1:]):
        frac = np.mean(stick[a:b])
        assert 0.3 < frac < 0.9
        e = ends[(ends > a) & (ends < b)]
        assert len(e) == 1
        xs = x[e[0] : b]
        assert np.ptp(xs) < 5 * FS / S0  # presliding only (micrometres) ...
        assert V_DRIVE * (t[b] - t[e[0]]) > 0.2  # ... while the spring end travels decimetres
        # the spring force is released below Fc during slip
        assert fs[a:b].min() < FC
    # slip phase: the mass overtakes the drive (velocity well above 0.1 m/s), never reverses much
    assert v.max() > 2 * V_DRIVE
    assert v.min() > -VS
    # the bristles stay bounded
    assert np.max(np.abs(z)) <= FS / S0 * (1 + 1e-12)
    assert P == pytest.approx(6.36, rel=0.02)  # the value this model gives (Radau agrees below)


def test_stick_slip_matches_radau(stick_slip):
    """Engine scheme at h = 5e-4 s vs Radau (rtol 1e-10) on the 3-state ODE, over 30 s.

    Tolerance on position, 5e-6 m: the engine's z coupling is low order (observed max
    position error 1.4e-6 m at h = 5e-4 s, ~2.4e-6 m at the end at h = 1e-3 s, with
    x up to 2.5 m), and the stick-slip phase is neutrally stable so timing errors
    accumulate over the four cycles rather than decay. 5e-6 m is ~3.5x the observed
    error, i.e. 2 ppm of the travel and a third of the bristle bound Fs/sigma0, yet
    20x smaller than the effect of a 1 % change in the least influential friction
    parameter (sigma1: 1e-4 m; sigma0: 1.2e-3 m; Fs: 0.1 m), which is checked below.
    """
    t, tr, sol = stick_slip
    ref = sol.sol(t)
    tol_x = 5e-6
    assert np.abs(tr[:, 0] - ref[0]).max() < tol_x
    # velocities agree too (slip speeds ~0.37 m/s, sharp transitions; observed 2.7e-6)
    assert np.abs(tr[:, 1] - ref[1]).max() < 2e-5
    # bristle states agree to 0.1 % of the bound (observed 2.3e-4 of it)
    assert np.abs(tr[:, 2] - ref[2]).max() < 1e-3 * FS / S0
    # the cross-check is sensitive: 1 % more bristle damping is visible at 10x the tolerance
    alt = FR._replace(sigma1=1.01 * S1)
    n = len(t)
    tr_alt = np.asarray(jax.jit(lambda: _sim_jax(_spring_force, H_SS_MECH, n, alt))())
    assert np.abs(tr_alt[:, 0] - ref[0]).max() > 10 * tol_x


# ---------------------------------------------------------------------------
# 5. Frictional lag (paper Fig. 4)
# ---------------------------------------------------------------------------

V_MEAN, V_AMP = 5.5e-4, 4.5e-4  # velocity between 1e-4 and 1e-3 m/s, never zero
N_PER = 4000  # steps per period
N_PERIODS = 13  # transients (time constant <= 0.15 s) gone before the last period


@jax.jit
def _lag_loop(w):
    """v(t) = V_MEAN + V_AMP sin(w t) imposed; z by the exact frozen-velocity update (midpoint v)."""
    h = 2 * jnp.pi / w / N_PER

    def body(z, k):
        t = k * h
        vm = V_MEAN + V_AMP * jnp.sin(w * (t + 0.5 * h))
        z1, _ = _z_update(z, vm, h, LG)
        v1 = V_MEAN + V_AMP * jnp.sin(w * (t + h))
        return z1, (v1, fm.force(v1, z1, fm.bristle(v1, LG)[0], LG), z1)

    _, (v, f, z) = lax.scan(body, jnp.asarray(0.0), jnp.arange(N_PER * N_PERIODS))
    return v[-N_PER - 1 :], f[-N_PER - 1 :], z[-N_PER - 1 :]


@pytest.fixture(scope="module")
def lag_loops():
    ws = jnp.array([0.05, 1.0, 10.0, 25.0])
    v, f, z = jax.vmap(_lag_loop)(ws)
    return np.asarray(ws), np.asarray(v), np.asarray(f), np.asarray(z)


def _loop_area(v, f):
    # time-ordered closed path integral of F dv: positive when F(v rising) > F(v falling)
    return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(v)))


def test_frictional_lag_hysteresis(lag_loops):
    ws, v, f, _ = lag_loops
    areas = np.array([_loop_area(v[i], f[i]) for i in range(len(ws))])
    devs = np.array([np.max(np.abs(f[i] - fss_np(v[i]))) for i in range(len(ws))])
    # the loop is closed (periodic regime reached)
    for i in range(len(ws)):
        assert abs(f[i, -1] - f[i, 0]) < 1e-9
    # friction is larger for increasing than for decreasing velocity (paper, Fig. 4):
    # at the mean velocity, rising at the start of the period, falling at its middle
    for i in (1, 2, 3):
        assert f[i, 0] > f[i, N_PER // 2]
        assert areas[i] > 0
    # the loop widens with frequency over the paper's range (1, 10, 25 rad/s)
    assert areas[1] < areas[2] < areas[3]
    assert areas[2] > 5 * areas[1]
    assert devs[1] < devs[2] < devs[3]
    # at 25 rad/s the lag is large: a tenth of the Stribeck drop
    assert devs[3] > 0.1 * (FS - FC)
    # very slow oscillation: the loop collapses onto the steady-state Stribeck curve
    assert devs[0] < 1e-3 * (FS - FC)
    assert areas[0] < 0.1 * areas[1]
    assert devs[0] / devs[1] < 0.1  # deviation ~ proportional to frequency
    # and the slow loop spans the falling Stribeck branch (it is not trivially flat)
    assert np.ptp(f[0]) > 0.5 * (fss_np(1e-4) - fss_np(1e-3))


def test_frictional_lag_matches_radau():
    """The frozen-velocity stepping of z under imposed v(t) against Radau on dz/dt."""
    w = 10.0
    v, f, z = (np.asarray(a) for a in _lag_loop(jnp.asarray(w)))
    T = 2 * math.pi / w
    t_end = N_PERIODS * T
    t = t_end - T + np.arange(N_PER + 1) * (T / N_PER)

    def vel(tt):
        return V_MEAN + V_AMP * math.sin(w * tt)

    def rhs(tt, y):
        vv = vel(tt)
        return [vv - S0 * abs(vv) * y[0] / g_np(vv)]

    def jac(tt, y):
        vv = vel(tt)
        return [[-S0 * abs(vv) / g_np(vv)]]

    sol = solve_ivp(rhs, (0.0, t_end), [0.0], method="Radau", rtol=1e-11, atol=1e-16, jac=jac, dense_output=True)
    zr = sol.sol(t)[0]
    np.testing.assert_allclose(z, zr, rtol=0, atol=1e-6 * FS / S0)
    vr = V_MEAN + V_AMP * np.sin(w * t)
    fr_ref = S0 * zr + S1 * (vr - S0 * np.abs(vr) * zr / g_np(vr)) + S2 * vr
    np.testing.assert_allclose(f, fr_ref, rtol=0, atol=1e-5)
