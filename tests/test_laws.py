"""The laws of MODEL.md sections 1-3 against plain numpy references written here (issue 10, item 7).

Every expected value below comes from a re-implementation of the MODEL.md equation in numpy
(with hand-derived partial derivatives, cross-checked by numpy central differences), from an
analytic limit, or from a numpy finite difference; none is obtained by calling the code under
test a second time. Only the stable entry points are used: the parameter pytrees, the
controllers' ``init``/``step``, the design model, ``plant.substep``/``load_force``, the
sensor chain and ``simulate``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ehss_jax.model import design_model as dm
from ehss_jax.model import plant
from ehss_jax.model import sensors
from ehss_jax.model.controllers import CONTROLLERS
from ehss_jax.model.params import (
    SENSOR_PRESETS,
    BSCGains,
    FrictionParams,
    LoadParams,
    Model,
    Params,
    PIDGains,
    PlantParams,
    Scenario,
    SensorParams,
    SimConfig,
    WFCGains,
)
from ehss_jax.simulate import TRAJ_FIELDS, simulate

F64 = jnp.float64
DT = 1e-3
COL = {name: i for i, name in enumerate(TRAJ_FIELDS)}

# A deliberately asymmetric model (A1 != A2, V01 != V02, Pr > 0, Fs != 2 Fc ...) so that a
# swapped area, volume or rail shows up in the comparisons.
ASYM_PLANT = PlantParams(A1=6.409e-4, A2=4.3e-4, m=55.0, Ps=7e6, Pr=2e5, beta=9e8, Ct=3e-12, B=3000.0,
                         V01=3e-4, V02=2.2e-4, kq=3.6e-8, tau_v=0.0, umax=10.0)
ASYM_FRICTION = FrictionParams(sigma0=2e4, sigma1=150.0, sigma2=60.0, Fc=35.0, Fs=70.0, vs=0.02)
ASYM_MODEL = Model(plant=ASYM_PLANT, friction=ASYM_FRICTION)

# One short closed-loop configuration shared by every short run (one compile per controller).
SHORT = SimConfig(duration=0.3, record_every=1, precision="float64")
LONG = SimConfig(duration=15.0, record_every=1, precision="float64")
_sim = jax.jit(simulate, static_argnums=(0, 5))


def run(controller, gains, params, scenario, config=SHORT, model=None):
    res = _sim(controller, gains, params, scenario, jax.random.key(0), config, Model() if model is None else model)
    return np.asarray(res.trajectory), res.metrics


# --- numpy references of the design model (MODEL.md section 3) ------------------------------


def np_volumes(x1, p):
    return p.V01 + p.A1 * x1, p.V02 - p.A2 * x1


def np_f3(x1, x2, P1, P2, p):
    V1, V2 = np_volumes(x1, p)
    return (p.A1**2 / V1 + p.A2**2 / V2) * p.beta * x2 + (p.A1 / V1 + p.A2 / V2) * p.beta * p.Ct * (P1 - P2)


def np_g3(x1, P1, P2, pos, p):
    V1, V2 = np_volumes(x1, p)
    R1 = np.sqrt(np.maximum(np.where(pos, p.Ps - P1, P1 - p.Pr), 0.0))
    R2 = np.sqrt(np.maximum(np.where(pos, P2 - p.Pr, p.Ps - P2), 0.0))
    return (p.A1 * R1 / V1 + p.A2 * R2 / V2) * p.kq * p.beta


def np_invert(num, x1, P1, P2, p):
    """u with g3(sign u) u = num: g3 > 0 on both branches, so sign u = sign num."""
    return num / np_g3(x1, P1, P2, num >= 0, p)


def random_points(rng, n, p):
    """Measurements and references: |x1| < 0.1 m, |x2| < 0.2 m/s, pressures in (0.1, 0.9) Ps."""
    x1 = rng.uniform(-0.1, 0.1, n)
    x2 = rng.uniform(-0.2, 0.2, n)
    x2[:4] = [1e-6, -3e-5, 0.0, 2e-4]  # inside the smoothing band of |x2| and exactly at 0
    P1 = rng.uniform(0.1, 0.9, n) * p.Ps
    P2 = rng.uniform(0.1, 0.9, n) * p.Ps
    ref = np.stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.3, 0.3, n), rng.uniform(-3, 3, n),
                    rng.uniform(-30, 30, n)], axis=1)
    return np.stack([x1, x2, P1, P2], axis=1), ref


def batched_step(name, gains, model):
    """The controller's step vmapped over (state, meas, ref, gains)."""
    ctrl = CONTROLLERS[name]

    def one(s, m_, r, g):
        return ctrl.step(s, m_, r, g, model, DT)

    g_axes = jax.tree_util.tree_map(lambda x: 0 if np.ndim(x) else None, gains)
    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, g_axes)))


def test_design_model_pieces_match_numpy():
    """dm.force, dm.f3, dm.g3 (both spool signs) and dm.invert against the section-3 formulas."""
    rng = np.random.default_rng(0)
    meas, _ = random_points(rng, 50, ASYM_PLANT)
    x1, x2, P1, P2 = meas.T
    p = ASYM_PLANT
    np.testing.assert_allclose(np.asarray(dm.force(P1, P2, ASYM_MODEL)), p.A1 * P1 - p.A2 * P2, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(dm.f3(x1, x2, P1, P2, ASYM_MODEL)), np_f3(x1, x2, P1, P2, p),
                               rtol=1e-13, atol=1e-9)
    for pos in (True, False):
        np.testing.assert_allclose(np.asarray(dm.g3(x1, P1, P2, pos, ASYM_MODEL)),
                                   np_g3(x1, P1, P2, np.full(50, pos), p), rtol=1e-13)
    num = rng.normal(0.0, 1e5, 50)
    u = np.asarray(dm.invert(num, x1, P1, P2, ASYM_MODEL))
    np.testing.assert_allclose(u, np_invert(num, x1, P1, P2, p), rtol=1e-13)
    assert np.all(np.sign(u) == np.sign(num))


# --- 1a. BSC ------------------------------------------------------------------------------


def np_bsc(meas, ref, g, md: Model):
    """BSC (MODEL.md section 3) in numpy with dalpha2 from hand-derived partials.

    alpha2 = m dx2eq + th3 x2 - k2 e2 with x2eq = dx1d - k1 e1, dx2eq = ddx1d - k1 (x2 - dx1d),
    differentiated along dx1 = x2, dx2 = (x3 - th3 x2)/m (the friction-free design model) and
    the reference's own derivatives.
    """
    p, f = md.plant, md.friction
    x1, x2, P1, P2 = meas.T
    r0, r1, r2, r3 = ref.T
    m, th3 = p.m, f.sigma1 + f.sigma2 + p.B
    k1, k2, k3 = g.k1, g.k2, g.k3
    e1 = x1 - r0
    x2eq = r1 - k1 * e1
    dx2eq = r2 - k1 * (x2 - r1)
    e2 = x2 - x2eq
    a2 = m * dx2eq + th3 * x2 - k2 * e2
    x3 = p.A1 * P1 - p.A2 * P2
    e3 = x3 - a2
    dx2 = (x3 - th3 * x2) / m
    # partials of a2 = m (r2 - k1 x2 + k1 r1) + th3 x2 - k2 (x2 - r1 + k1 (x1 - r0))
    a_x1, a_x2 = -k1 * k2, th3 - m * k1 - k2
    a_r0, a_r1, a_r2 = k1 * k2, m * k1 + k2, m
    da2 = a_x1 * x2 + a_x2 * dx2 + a_r0 * r1 + a_r1 * r2 + a_r2 * r3
    f3 = np_f3(x1, x2, P1, P2, p)
    num = f3 + da2 - k3 * e3
    u = np_invert(num, x1, P1, P2, p)
    terms = dict(e1=e1, x2eq=x2eq, e2=e2, alpha2=a2, e3=e3, dalpha2=da2, f3=f3, num=num)

    def a2_of(x1_, x2_, r0_, r1_, r2_):
        return m * (r2_ - k1 * (x2_ - r1_)) + th3 * x2_ - k2 * (x2_ - (r1_ - k1 * (x1_ - r0_)))

    return u, terms, a2_of, (x1, x2, r0, r1, r2), (x2, dx2, r1, r2, r3)


def test_bsc_law_at_random_points():
    """BSC's u at 50 random states, references and gains against the numpy law (1e-11 of its
    largest term); the hand-derived dalpha2 is checked first by a numpy central difference."""
    rng = np.random.default_rng(1)
    n = 50
    meas, ref = random_points(rng, n, ASYM_PLANT)
    gains = BSCGains(k1=rng.uniform(5, 200, n), k2=rng.uniform(100, 2e4, n), k3=rng.uniform(10, 500, n))
    u_ref, t, a2_of, primals, tangents = np_bsc(meas, ref, gains, ASYM_MODEL)

    # the reference's own dalpha2: central difference of its alpha2 along the stated direction
    eps = 1e-6
    fd = (a2_of(*(x + eps * d for x, d in zip(primals, tangents)))
          - a2_of(*(x - eps * d for x, d in zip(primals, tangents)))) / (2 * eps)
    np.testing.assert_allclose(a2_of(*primals), t["alpha2"], rtol=1e-13, atol=1e-9)
    np.testing.assert_allclose(t["dalpha2"], fd, rtol=1e-6, atol=1e-6 * np.max(np.abs(fd)))

    state = jnp.zeros((n, 1))
    _, u = batched_step("bsc", gains, ASYM_MODEL)(state, jnp.asarray(meas), jnp.asarray(ref), gains)
    u = np.asarray(u)
    scale = (np.abs(t["f3"]) + np.abs(t["dalpha2"]) + gains.k3 * np.abs(t["e3"])) / np_g3(
        meas[:, 0], meas[:, 2], meas[:, 3], t["num"] >= 0, ASYM_PLANT)
    assert np.all(np.abs(u - u_ref) <= 1e-11 * scale), np.max(np.abs(u - u_ref) / scale)
    # every term matters at this tolerance (the test would see any one of them dropped or mis-signed)
    for name in ("f3", "dalpha2", "e3"):
        assert np.median(np.abs(t[name]) / (np.abs(t["f3"]) + np.abs(t["dalpha2"]) + np.abs(t["e3"]))) > 1e-3, name
    assert (u > 0).any() and (u < 0).any()


# --- 1b. w/FC ------------------------------------------------------------------------------


def np_wfc(state, meas, ref, g, md: Model, dt):
    """w/FC (MODEL.md eqs. 11, 13, 22, 25, 31-33, 36) in numpy; dalpha2c from hand-derived partials.

    Discrete conventions (from the package's documented design): Euler update then clip for
    the projections, dalpha2c fed the projected rates (new - old)/dt, |x2| ~ sqrt(x2^2+eps^2),
    integral term -kI*int(e1) in x2eq with d(int e1)/dt = e1.
    """
    p, f = md.plant, md.friction
    x1, x2, P1, P2 = meas.T
    r0, r1, r2, r3 = ref.T
    th = state[:, :4]
    z1, z2, ie1 = state[:, 4], state[:, 5], state[:, 6]
    m = p.m
    K2, K3 = g.k2s1 + g.k2s2, g.k3s1 + g.k3s2
    k1, kI = g.k1, g.kI

    def h_and_dh(v):
        ex = np.exp(-((v / f.vs) ** 2))
        gg = (f.Fc + (f.Fs - f.Fc) * ex) / f.sigma0
        dg = (f.Fs - f.Fc) / f.sigma0 * ex * (-2.0 * v / f.vs**2)
        s = np.sqrt(v * v + g.abs_eps**2)
        return s / gg, (v / s) / gg - s * dg / gg**2

    def a2_of(x1_, x2_, th_, z1_, z2_, ie1_, r0_, r1_, r2_):
        e1_ = x1_ - r0_
        x2eq_ = r1_ - k1 * e1_ - kI * ie1_
        dx2eq_ = r2_ - k1 * (x2_ - r1_) - kI * e1_
        h_ = h_and_dh(x2_)[0]
        return (th_[:, 0] * z1_ - th_[:, 1] * h_ * z2_ + th_[:, 2] * x2_ + th_[:, 3]
                + m * dx2eq_ - K2 * (x2_ - x2eq_))

    h, dh = h_and_dh(x2)
    e1 = x1 - r0
    x2eq = r1 - k1 * e1 - kI * ie1
    e2 = x2 - x2eq
    a2 = a2_of(x1, x2, th, z1, z2, ie1, r0, r1, r2)
    a_x2 = -th[:, 1] * z2 * dh + th[:, 2] - m * k1 - K2
    x3 = p.A1 * P1 - p.A2 * P2
    e3 = x3 - a2
    dz1 = x2 - h * z1 - g.gamma1 * e2                       # (11)
    dz2 = x2 - h * z2 + g.gamma2 * h * e2
    phi2 = np.stack([-z1, h * z2, -x2, -np.ones_like(x2)], axis=1)    # (25)
    phi3 = -(a_x2 / m)[:, None] * phi2                                 # (36)
    G = np.stack([g.G1, g.G2, g.G3, g.G4], axis=-1)
    dth = G * (phi2 * e2[:, None] + phi3 * e3[:, None])                # (13) before projection
    nom = np.array([f.sigma0, f.sigma1, f.sigma1 + f.sigma2 + p.B, 0.0])
    th_lo = np.reshape(g.th_lo, (-1, 1))
    th_hi = np.reshape(g.th_hi, (-1, 1))
    t4 = np.reshape(g.th4_max, (-1, 1))
    lo = np.concatenate([th_lo * nom[:3], -t4], axis=1)
    hi = np.concatenate([th_hi * nom[:3], t4], axis=1)
    zmax = (f.Fc / f.sigma0) + (f.Fs - f.Fc) / f.sigma0   # alpha0 + alpha1
    th_new = np.minimum(np.maximum(th + dt * dth, lo), hi)
    z1_new = np.clip(z1 + dt * dz1, -zmax, zmax)
    z2_new = np.clip(z2 + dt * dz2, -zmax, zmax)
    rth, rz1, rz2 = (th_new - th) / dt, (z1_new - z1) / dt, (z2_new - z2) / dt
    dx2h = (x3 - th[:, 0] * z1 + th[:, 1] * h * z2 - th[:, 2] * x2 - th[:, 3]) / m     # (32)
    # hand-derived partials of (22)
    a_x1 = -K2 * k1 - m * kI
    a_ie1 = -K2 * kI
    a_th = np.stack([z1, -h * z2, x2, np.ones_like(x2)], axis=1)
    a_z1, a_z2 = th[:, 0], -th[:, 1] * h
    a_r0, a_r1, a_r2 = K2 * k1 + m * kI, m * k1 + K2, m
    da2c = (a_x1 * x2 + a_x2 * dx2h + np.sum(a_th * rth, axis=1) + a_z1 * rz1 + a_z2 * rz2 + a_ie1 * e1
            + a_r0 * r1 + a_r1 * r2 + a_r2 * r3)                                            # (31)
    f3 = np_f3(x1, x2, P1, P2, p)
    num = f3 + da2c - K3 * e3
    u = np_invert(num, x1, P1, P2, p)                                                     # (33)
    new_state = np.concatenate([th_new, z1_new[:, None], z2_new[:, None], (ie1 + dt * e1)[:, None]], axis=1)
    primals = (x1, x2, th, z1, z2, ie1, r0, r1, r2)
    tangents = (x2, dx2h, rth, rz1, rz2, e1, r1, r2, r3)
    terms = dict(alpha2=a2, dalpha2c=da2c, e2=e2, e3=e3, f3=f3, num=num, dth=dth, lo=lo, hi=hi, zmax=zmax,
                 a_x2=a_x2)
    return u, new_state, terms, a2_of, primals, tangents


def _random_wfc(rng, n, md):
    f, p = md.friction, md.plant
    loguni = lambda a, b: np.exp(rng.uniform(np.log(a), np.log(b), n))  # noqa: E731
    gains = WFCGains(
        k1=rng.uniform(5, 200, n), k2s1=rng.uniform(50, 5e3, n), k2s2=rng.uniform(0, 5e3, n),
        k3s1=rng.uniform(5, 300, n), k3s2=rng.uniform(0, 300, n), kI=rng.uniform(1, 2000, n),
        gamma1=rng.uniform(0.01, 5, n), gamma2=rng.uniform(1e-3, 1, n),
        G1=loguni(1e2, 1e9), G2=loguni(1e-2, 1e4), G3=loguni(1e-2, 1e4), G4=loguni(1e-3, 1e3),
        th_lo=rng.uniform(0.05, 0.9, n), th_hi=rng.uniform(1.2, 20, n), th4_max=rng.uniform(20, 1000, n),
        abs_eps=loguni(1e-5, 1e-3),
    )
    nom = np.array([f.sigma0, f.sigma1, f.sigma1 + f.sigma2 + p.B])
    lo = np.concatenate([gains.th_lo[:, None] * nom, -gains.th4_max[:, None]], axis=1)
    hi = np.concatenate([gains.th_hi[:, None] * nom, gains.th4_max[:, None]], axis=1)
    th = rng.uniform(lo, hi)
    th[:8] = np.where(rng.uniform(size=(8, 4)) < 0.5, lo[:8], hi[:8])  # some estimates start on a bound
    zm = f.Fs / f.sigma0
    z = rng.uniform(-zm, zm, (n, 2))
    z[8:12] = zm * np.array([[1, -1], [-1, 1], [1, 1], [-1, -1]])
    ie1 = rng.normal(0, 2e-3, n)
    return gains, np.concatenate([th, z, ie1[:, None]], axis=1)


def test_wfc_law_at_random_points():
    """w/FC's u and new state [th^, z1^, z2^, int e1] at 50 random points (every gain non-zero, some
    estimates on their bounds, some projections active) against the numpy law; the hand-derived
    dalpha2c is checked first by a numpy central difference of the numpy alpha2."""
    rng = np.random.default_rng(2)
    n = 50
    md = ASYM_MODEL
    meas, ref = random_points(rng, n, md.plant)
    gains, state = _random_wfc(rng, n, md)
    u_ref, s_ref, t, a2_of, primals, tangents = np_wfc(state, meas, ref, gains, md, DT)

    eps = 1e-7
    plus = a2_of(*(x + eps * d for x, d in zip(primals, tangents)))
    minus = a2_of(*(x - eps * d for x, d in zip(primals, tangents)))
    fd = (plus - minus) / (2 * eps)
    ok = np.abs(primals[1]) > 1e-2  # central differences of the smoothed |x2| need |x2| >> eps*dx2^
    np.testing.assert_allclose(t["dalpha2c"][ok], fd[ok], rtol=1e-5, atol=1e-7 * np.max(np.abs(fd)))
    # and d(alpha2)/d(x2) (phi3) against a central difference in x2 alone, at every point
    hx = 1e-9
    x1p, x2p, rest = primals[0], primals[1], primals[2:]
    fdx2 = (a2_of(x1p, x2p + hx, *rest) - a2_of(x1p, x2p - hx, *rest)) / (2 * hx)
    np.testing.assert_allclose(t["a_x2"], fdx2, rtol=1e-5, atol=1e-5 * np.max(np.abs(fdx2)))

    # the sample exercises both sides of every projection
    th_moved = state[:, :4] + DT * t["dth"]
    assert np.any((th_moved < t["lo"]) | (th_moved > t["hi"])) and np.any((th_moved > t["lo"]) & (th_moved < t["hi"]))
    assert np.any(np.abs(s_ref[:, 4:6]) == t["zmax"])

    s_new, u = batched_step("wfc", gains, md)(jnp.asarray(state), jnp.asarray(meas), jnp.asarray(ref), gains)
    u, s_new = np.asarray(u), np.asarray(s_new)
    scale = (np.abs(t["f3"]) + np.abs(t["dalpha2c"]) + (gains.k3s1 + gains.k3s2) * np.abs(t["e3"])) / np_g3(
        meas[:, 0], meas[:, 2], meas[:, 3], t["num"] >= 0, md.plant)
    assert np.all(np.abs(u - u_ref) <= 1e-11 * scale), np.max(np.abs(u - u_ref) / scale)
    np.testing.assert_allclose(s_new[:, :4], s_ref[:, :4], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(s_new[:, 4:6], s_ref[:, 4:6], rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(s_new[:, 6], s_ref[:, 6], rtol=1e-13, atol=1e-18)
    # the adaptation and observers actually moved the state (so a frozen state would fail)
    assert np.median(np.abs(s_ref[:, :4] - state[:, :4]) / np.abs(t["hi"])) > 1e-6
    assert np.median(np.abs(s_ref[:, 4:6] - state[:, 4:6])) > 1e-7


def test_wfc_init_is_nominal_theta():
    """init: theta^ = [sigma0, sigma1, sigma1+sigma2+B, 0] of the model, z^ = 0, int e1 = 0."""
    s = np.asarray(CONTROLLERS["wfc"].init(WFCGains(), ASYM_MODEL, F64))
    f, p = ASYM_FRICTION, ASYM_PLANT
    np.testing.assert_allclose(s, [f.sigma0, f.sigma1, f.sigma1 + f.sigma2 + p.B, 0, 0, 0, 0], rtol=1e-15)


# --- 2. design model = truth plant's dx3/dt for tau_v = 0 ------------------------------------


def _random_plant_states(rng, n, p, fr):
    zb = fr.Fs / fr.sigma0
    u = rng.uniform(0.05, 1.0, n) * p.umax * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    return np.stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.2, 0.2, n), rng.uniform(0.1, 0.9, n) * p.Ps,
                     rng.uniform(0.1, 0.9, n) * p.Ps, rng.uniform(-zb, zb, n), u], axis=1), u


# plant.substep vmapped over states and commands; parameters and step are traced (one compile)
_substeps = jax.jit(jax.vmap(lambda x, us, t, h, d, prm: plant.substep(x, us, t, h, d, prm, prm.plant.m),
                             in_axes=(0, 0, None, None, None, None)))


def _dx3_fd(x, us, prm, h):
    xn = np.asarray(_substeps(jnp.asarray(x), jnp.asarray(us), 0.0, h, 0.0, prm))
    p = prm.plant
    return ((p.A1 * xn[:, 2] - p.A2 * xn[:, 3]) - (p.A1 * x[:, 2] - p.A2 * x[:, 3])) / h


def test_design_model_is_the_truth_dx3_for_an_ideal_valve():
    """With tau_v = 0 and the controller's model equal to the truth, g3(sign u) u - f3 equals the
    truth plant's dx3/dt (x3 = A1 P1 - A2 P2), measured by a forward difference of plant.substep over
    h = 1e-8 s, at 40 random in-stroke states with both signs of u."""
    rng = np.random.default_rng(3)
    prm = Params(plant=ASYM_PLANT, friction=ASYM_FRICTION)
    x, u = _random_plant_states(rng, 40, ASYM_PLANT, ASYM_FRICTION)
    fd = _dx3_fd(x, u, prm, 1e-8)
    y, v, P1, P2 = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
    pred = np.asarray(dm.g3(y, P1, P2, u >= 0, ASYM_MODEL)) * u - np.asarray(dm.f3(y, v, P1, P2, ASYM_MODEL))
    ref = np_g3(y, P1, P2, u >= 0, ASYM_PLANT) * u - np_f3(y, v, P1, P2, ASYM_PLANT)
    scale = np.abs(np_g3(y, P1, P2, u >= 0, ASYM_PLANT) * u) + np.abs(np_f3(y, v, P1, P2, ASYM_PLANT))
    assert np.all(np.abs(fd - pred) <= 1e-5 * scale), np.max(np.abs(fd - pred) / scale)
    assert np.all(np.abs(pred - ref) <= 1e-12 * scale)
    # the wrong spool branch is far off: the test sees the sign convention
    wrong = np_g3(y, P1, P2, u < 0, ASYM_PLANT) * u - np_f3(y, v, P1, P2, ASYM_PLANT)
    assert np.median(np.abs(fd - wrong) / scale) > 1e-2


# Found by this test: the first RK4 stage used the previous spool position xv0 for an ideal valve
# (a (1/6) Q(xv0) + (5/6) Q(us) mix over the first substep after each command change); fixed in
# plant._step. For 0 < tau_v < h the first-stage error is still O(h) where exp(-h/tau_v) > 0.
def test_ideal_valve_has_no_memory_of_the_previous_spool_position():
    """tau_v = 0: dx3/dt over a tiny step from xv0 = -us equals g3(sign us) us - f3 (the state's
    xv0 must not matter: the MODEL.md valve is algebraic, xv = sat(u), when tau_v = 0)."""
    rng = np.random.default_rng(4)
    prm = Params(plant=ASYM_PLANT, friction=ASYM_FRICTION)
    x, u = _random_plant_states(rng, 20, ASYM_PLANT, ASYM_FRICTION)
    x[:, 5] = -u  # the spool still where the previous, opposite command left it
    fd = _dx3_fd(x, u, prm, 1e-8)
    y, v, P1, P2 = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
    ref = np_g3(y, P1, P2, u >= 0, ASYM_PLANT) * u - np_f3(y, v, P1, P2, ASYM_PLANT)
    scale = np.abs(np_g3(y, P1, P2, u >= 0, ASYM_PLANT) * u) + np.abs(np_f3(y, v, P1, P2, ASYM_PLANT))
    assert np.max(np.abs(fd - ref) / scale) <= 1e-5


# --- 3. the load d(t) ------------------------------------------------------------------------


def np_load(t, L):
    """MODEL.md: constant + step (at step_time, amplitude) + sinusoid (amplitude, frequency, phase)."""
    return L.d0 + np.where(t >= L.step_time, L.step_amp, 0.0) + L.sin_amp * np.sin(2 * np.pi * L.sin_freq * t
                                                                                    + L.sin_phase)


def test_load_force_is_the_model_definition():
    rng = np.random.default_rng(5)
    for _ in range(5):
        L = LoadParams(d0=rng.normal(0, 300), step_amp=rng.normal(0, 500), step_time=rng.uniform(0.1, 2),
                       sin_amp=rng.normal(0, 200), sin_freq=rng.uniform(0.1, 20), sin_phase=rng.uniform(-3, 3))
        t = np.concatenate([rng.uniform(0, 3, 200), [L.step_time - 1e-9, L.step_time + 1e-9, 0.0]])
        np.testing.assert_allclose(np.asarray(plant.load_force(jnp.asarray(t), L)), np_load(t, L),
                                   rtol=1e-12, atol=1e-9)
    # each term alone
    t = np.linspace(0, 2, 101)
    np.testing.assert_allclose(np.asarray(plant.load_force(jnp.asarray(t), LoadParams(d0=7.0))), 7.0, rtol=0)
    st = np.asarray(plant.load_force(jnp.asarray(t), LoadParams(step_amp=5.0, step_time=1.005)))
    np.testing.assert_array_equal(st, np.where(t > 1.005, 5.0, 0.0))
    np.testing.assert_allclose(
        np.asarray(plant.load_force(jnp.asarray(t), LoadParams(sin_amp=3.0, sin_freq=2.5, sin_phase=0.7))),
        3.0 * np.sin(2 * np.pi * 2.5 * t + 0.7), rtol=1e-12, atol=1e-12)
    # the default load is zero, the random part is not in load_force
    np.testing.assert_array_equal(np.asarray(plant.load_force(jnp.asarray(t), LoadParams(rand_std=50.0))), 0.0)


FRICTIONLESS = FrictionParams(sigma0=1e4, sigma1=0.0, sigma2=0.0, Fc=0.0, Fs=0.0, vs=0.01)


def test_load_gives_the_free_body_acceleration():
    """From rest with A1 P1 = A2 P2 and no friction, a tiny substep gives dv/dt = -d(t)/m (the load
    opposes the piston) with d(t) the full deterministic load at the step's time."""
    rng = np.random.default_rng(6)
    for _ in range(4):
        L = LoadParams(d0=rng.normal(0, 300), step_amp=rng.normal(0, 500), step_time=0.4,
                       sin_amp=rng.normal(0, 200), sin_freq=rng.uniform(0.5, 5), sin_phase=rng.uniform(-3, 3))
        m = rng.uniform(20, 300)
        pp = PlantParams(m=m, tau_v=0.0)
        prm = Params(plant=pp, friction=FRICTIONLESS, load=L)
        x0 = np.array([0.01, 0.0, 0.5 * pp.Ps, 0.5 * pp.Ps, 0.0, 0.0])
        for t in (0.2, 0.7):
            h = 1e-8
            d_extra = rng.normal(0, 50)
            x1 = np.asarray(plant.substep(jnp.asarray(x0), 0.0, t, h, d_extra, prm, m))
            np.testing.assert_allclose(x1[1] / h, -(np_load(t, L) + d_extra) / m, rtol=1e-5)


def test_constant_load_on_locked_valve_gives_the_leakage_creep():
    """Open loop (zero command, so the valve stays shut) on a frictionless plant with A1 = A2 = A: a
    constant load d settles to the exact steady creep v = -Ct d/(A^2 + Ct B), with A(P1-P2) = d + B v
    (dP1 = dP2 = 0 needs A v = -Ct (P1-P2), the force balance m dv = 0 the rest). A load step at
    0.15 s moves it to the creep of the new load."""
    pp = PlantParams(tau_v=1.0 / (2 * np.pi * 100))
    L = LoadParams(d0=800.0, step_amp=-1500.0, step_time=0.15)
    prm = Params(plant=pp, friction=FRICTIONLESS, load=L, sensors=SENSOR_PRESETS["clean"])
    tr, _ = run("pid", PIDGains(kp=0.0, ki=0.0, kd=0.0), prm, Scenario(amp=0.0))
    assert np.all(tr[:, COL["u_applied"]] == 0.0) and np.all(tr[:, COL["xv"]] == 0.0)
    A, Ct, B = pp.A1, pp.Ct, pp.B
    k_before = int(round(0.149 / DT))
    for k, d in ((k_before, L.d0), (len(tr) - 1, L.d0 + L.step_amp)):
        v_ss = -Ct * d / (A**2 + Ct * B)
        np.testing.assert_allclose(tr[k, COL["v"]], v_ss, rtol=1e-5)
        np.testing.assert_allclose(A * (tr[k, COL["P1"]] - tr[k, COL["P2"]]), d + B * v_ss, rtol=1e-5)
    assert abs(tr[k_before, COL["v"]]) > 1e-3  # a visible creep (mm/s), not a plant at rest


@pytest.mark.parametrize("bw", [10.0, 100.0])
def test_random_load_is_a_first_order_process_with_the_stated_std(bw):
    """The band-limited random load is not recorded, so it is reconstructed from its effect: with a
    shut valve, no friction and a near-zero bulk modulus (pressures frozen, Ct = 0), m dv = x3 - B v - d_k
    over each sample, whose exact solution gives d_k from v[k], v[k+1]. Its stationary standard
    deviation must be rand_std and its lag-1 correlation exp(-2 pi bw T) at 1 kHz."""
    std = 10.0
    pp = PlantParams(beta=1.0, Ct=0.0, B=2000.0, m=40.0)
    prm = Params(plant=pp, friction=FRICTIONLESS, load=LoadParams(rand_std=std, rand_bw=bw),
                 sensors=SENSOR_PRESETS["clean"])
    tr, met = run("pid", PIDGains(kp=0.0, ki=0.0, kd=0.0), prm, Scenario(amp=0.0), config=LONG)
    assert not bool(met.diverged)
    v = tr[:, COL["v"]]
    x3 = pp.A1 * tr[:, COL["P1"]] - pp.A2 * tr[:, COL["P2"]]
    c = math.exp(-pp.B * DT / pp.m)
    d = x3[:-1] - pp.B * (v[1:] - c * v[:-1]) / (1.0 - c)
    assert np.max(np.abs(x3)) < 1e-3  # the pressure force is negligible, as designed
    d = d[300:]  # the process starts at 0: leave its transient
    n = d.size
    a = math.exp(-2 * math.pi * bw * DT)
    r1 = np.sum((d[1:] - d.mean()) * (d[:-1] - d.mean())) / np.sum((d - d.mean()) ** 2)
    # four standard errors of the AR(1) estimators (std, lag-1 correlation, mean); the wrong
    # pole exp(-bw T) (0.990 and 0.905) or an innovation without sqrt(1 - a^2) are far outside
    assert abs(np.std(d) / std - 1.0) < 4 * math.sqrt((1 + a * a) / (2 * (1 - a * a) * n)), np.std(d)
    assert abs(r1 - a) < 4 * math.sqrt((1 - a * a) / n), (r1, a)
    assert abs(d.mean()) < 4 * std * math.sqrt((1 + a) / ((1 - a) * n)), d.mean()


# --- 4. the bench sensor chain ---------------------------------------------------------------


def test_presets_are_the_documented_ones():
    b, c = SENSOR_PRESETS["bench"], SENSOR_PRESETS["clean"]
    assert (b.pos_quant, b.p_noise, b.delay, b.vel_filtered, b.vel_cutoff) == (1e-6, 5e3, 1.0, 1.0, 200.0)
    assert (c.pos_quant, c.pos_noise, c.p_noise, c.delay, c.vel_filtered) == (0.0, 0.0, 0.0, 0.0, 0.0)


def _measure_batch(x, noise, s, ym_prev=None, v_f=None):
    n = x.shape[0]
    ym_prev = np.zeros(n) if ym_prev is None else ym_prev
    v_f = np.zeros(n) if v_f is None else v_f
    f = jax.jit(jax.vmap(lambda xi, yp, vf, ni: sensors.measure(xi, yp, vf, ni, s, DT)))
    meas, ym, vf = f(jnp.asarray(x), jnp.asarray(ym_prev), jnp.asarray(v_f), jnp.asarray(noise))
    return np.asarray(meas), np.asarray(ym), np.asarray(vf)


def test_quantiser_gives_exact_multiples_within_half_a_step():
    rng = np.random.default_rng(7)
    q = 1e-6
    y = np.concatenate([rng.uniform(-0.15, 0.15, 2000), rng.uniform(-3e-6, 3e-6, 200), [0.0, 0.5e-6 + 1e-12]])
    yq = np.asarray(sensors.quantise(jnp.asarray(y), q))
    n = np.round(yq / q)
    assert np.all(np.abs(yq - n * q) <= 1e-15 * np.maximum(np.abs(yq), q))
    assert np.all(np.abs(yq - y) <= 0.5 * q * (1 + 1e-9))
    np.testing.assert_array_equal(n, np.round(y / q))  # the nearest multiple
    np.testing.assert_array_equal(np.asarray(sensors.quantise(jnp.asarray(y), 0.0)), y)
    # through measure with the bench preset and no position noise
    x = np.zeros((y.size, 6))
    x[:, 0] = y
    meas, ym, _ = _measure_batch(x, np.zeros((y.size, 3)), SENSOR_PRESETS["bench"])
    np.testing.assert_array_equal(meas[:, 0], yq)
    np.testing.assert_array_equal(ym, yq)


def test_quantiser_in_the_loop():
    """Bench preset in a closed loop: the measured positions, reconstructed from the recorded
    velocity estimate by inverting the filter, are multiples of 1 um within half a step of y."""
    s = SENSOR_PRESETS["bench"]._replace(p_noise=0.0)
    prm = Params(sensors=s)
    tr, _ = run("pid", PIDGains(), prm, Scenario(amp=0.01, freq=2.0))
    a = math.exp(-2 * math.pi * s.vel_cutoff * DT)
    vf = tr[:, COL["x2_meas"]]
    dym = (vf - a * np.concatenate([[0.0], vf[:-1]])) * DT / (1 - a)
    ym = np.cumsum(dym)  # ym_prev starts at y0 = 0
    y = tr[:, COL["y"]]
    assert np.max(np.abs(ym - np.round(ym / 1e-6) * 1e-6)) < 1e-12
    assert np.max(np.abs(ym - y)) <= 0.5e-6 + 1e-12
    assert np.ptp(y) > 1e-3


def test_position_and_pressure_noise_levels():
    """measure with standard normals supplied: measured - true is exactly sigma * n, with the stated
    sample standard deviation (position 3 um, pressures the bench's 5 kPa)."""
    rng = np.random.default_rng(8)
    n = 4000
    x = np.stack([rng.uniform(-0.1, 0.1, n), rng.normal(0, 0.1, n), rng.uniform(1e6, 6e6, n),
                  rng.uniform(1e6, 6e6, n), np.zeros(n), np.zeros(n)], axis=1)
    w = rng.standard_normal((n, 3))
    s = SENSOR_PRESETS["bench"]._replace(pos_quant=0.0, pos_noise=3e-6)
    meas, _, _ = _measure_batch(x, w, s)
    np.testing.assert_allclose(meas[:, 0] - x[:, 0], 3e-6 * w[:, 0], rtol=1e-6, atol=1e-17)
    np.testing.assert_allclose(meas[:, 2:] - x[:, 2:4], 5e3 * w[:, 1:], rtol=1e-6, atol=1e-8)
    for err, sigma in ((meas[:, 0] - x[:, 0], 3e-6), (meas[:, 2] - x[:, 2], 5e3), (meas[:, 3] - x[:, 3], 5e3)):
        assert abs(np.std(err) / sigma - 1) < 0.05
    # with quantisation on top, the error is the noise plus at most half a step
    meas_q, _, _ = _measure_batch(x, w, s._replace(pos_quant=1e-6))
    assert np.all(np.abs(meas_q[:, 0] - x[:, 0] - 3e-6 * w[:, 0]) <= 0.5e-6 * (1 + 1e-6))
    # and the reading is still an encoder count: noise enters before the quantiser
    assert np.all(np.abs(meas_q[:, 0] - np.round(meas_q[:, 0] / 1e-6) * 1e-6) <= 1e-15)
    # ideal velocity when unfiltered
    meas_i, _, _ = _measure_batch(x, w, s._replace(vel_filtered=0.0))
    np.testing.assert_array_equal(meas_i[:, 1], x[:, 1])


@pytest.mark.parametrize("delay", [0.0, 1.0])
def test_computation_delay(delay):
    """u_applied[k] = sat(u[k-1]) with delay = 1 (u_applied[0] = 0) and sat(u[k]) with delay = 0."""
    umax = 1.5
    s = SENSOR_PRESETS["clean"]._replace(delay=delay)
    prm = Params(plant=PlantParams(umax=umax), sensors=s)
    tr, _ = run("pid", PIDGains(kp=800.0, ki=500.0), prm, Scenario(amp=0.01, freq=3.0))
    u, ua = tr[:, COL["u"]], tr[:, COL["u_applied"]]
    assert np.any(np.abs(u) > umax) and np.any(np.abs(u) < 0.9 * umax)
    if delay:
        expect = np.clip(np.concatenate([[0.0], u[:-1]]), -umax, umax)
        other = np.clip(u, -umax, umax)
    else:
        expect, other = np.clip(u, -umax, umax), np.clip(np.concatenate([[0.0], u[:-1]]), -umax, umax)
    np.testing.assert_allclose(ua, expect, rtol=1e-13, atol=1e-15)
    assert np.max(np.abs(ua - other)) > 1e-3


def _filter_response(freqs, fc, amp=1e-3, n=1500):
    """Drive measure with y_k = amp sin(2 pi f k T) (no quantiser, no noise)."""
    s = SensorParams(pos_quant=0.0, pos_noise=0.0, p_noise=0.0, delay=0.0, vel_filtered=1.0, vel_cutoff=fc)

    def one(f):
        def body(carry, k):
            ym_prev, vf = carry
            y = amp * jnp.sin(2 * jnp.pi * f * k * DT)
            x = jnp.stack([y, 0.0 * y, 0.0 * y, 0.0 * y, 0.0 * y, 0.0 * y])
            meas, ym, vf = sensors.measure(x, ym_prev, vf, jnp.zeros(3), s, DT)
            return (ym, vf), meas[1]

        return jax.lax.scan(body, (jnp.zeros(()), jnp.zeros(())), jnp.arange(n, dtype=F64))[1]

    return np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(freqs, dtype=F64)))


@pytest.mark.parametrize("fc,freqs", [(20.0, [2.0, 20.0, 60.0, 200.0]), (200.0, [10.0, 100.0, 200.0, 400.0])])
def test_velocity_filter_response(fc, freqs):
    """Steady-state velocity estimate of a sampled sine against the analytic response of
    v_f[k] = a v_f[k-1] + (1-a)(ym[k]-ym[k-1])/T, a = exp(-2 pi fc T), i.e.
    H(z) = (1-a)/T (1 - 1/z)/(1 - a/z) at z = exp(j w T), gain and phase sample by sample."""
    amp, n = 1e-3, 1500
    out = _filter_response(freqs, fc, amp, n)
    k = np.arange(n)
    a = math.exp(-2 * math.pi * fc * DT)
    for f, v in zip(freqs, out):
        zinv = np.exp(-1j * 2 * np.pi * f * DT)
        H = (1 - a) / DT * (1 - zinv) / (1 - a * zinv)
        expect = amp * np.imag(H * np.exp(1j * 2 * np.pi * f * DT * k))
        sl = slice(500, None)
        np.testing.assert_allclose(v[sl], expect[sl], rtol=0, atol=1e-9 * amp * 2 * np.pi * f)
        # the response a wrong pole (exp(-fc T)) would give is far from it
        aw = math.exp(-fc * DT)
        Hw = (1 - aw) / DT * (1 - zinv) / (1 - aw * zinv)
        assert abs(abs(Hw) - abs(H)) / abs(H) > 1e-2


def test_velocity_filter_minus_3db_near_cutoff():
    """fc = 20 Hz << 1/T: the measured gain relative to the ideal derivative is 1/sqrt(2) at fc
    (least-squares fit of the steady-state sine), ~1 a decade below and ~0.1 a decade above."""
    fc, amp, n = 20.0, 1e-3, 1500
    freqs = [2.0, fc, 200.0]
    out = _filter_response(freqs, fc, amp, n)
    k = np.arange(n)[500:]
    gains = []
    for f, v in zip(freqs, out):
        w = 2 * np.pi * f
        M = np.stack([np.sin(w * k * DT), np.cos(w * k * DT)], axis=1)
        c, *_ = np.linalg.lstsq(M, v[500:], rcond=None)
        gains.append(np.hypot(*c) / (amp * w))
    assert abs(gains[1] - 1 / math.sqrt(2)) < 0.01, gains
    assert abs(gains[0] - 1) < 0.01, gains
    assert abs(gains[2] - fc / 200.0) < 0.02, gains


# --- 5. PID anti-windup ------------------------------------------------------------------------


def np_pid(errors, g: PIDGains, umax, dt):
    """Discrete PID: backward-Euler derivative filter tf dd/dt + d = de/dt, conditional integration
    (integrate only while |u| < umax or sign(e) != sign(u)); state starts at zero."""
    integ = d = e_prev = 0.0
    us, states, frozen = [], [], []
    for e in errors:
        d = (g.tf * d + (e - e_prev)) / (g.tf + dt)
        u = g.kp * e + g.ki * integ + g.kd * d
        free = abs(u) < umax or np.sign(e) != np.sign(u)
        frozen.append(not free)
        if free:
            integ += e * dt
        e_prev = e
        us.append(u)
        states.append((integ, d, e))
    return np.array(us), np.array(states), np.array(frozen)


def test_pid_conditional_integration_anti_windup():
    """Over an error sequence that drives the PID into saturation, holds it there and brings it
    back, the command and state [int e, de_f, e_prev] match the numpy PID; while saturated with
    sign(e) == sign(u) the integral does not grow."""
    umax = 4.0
    g = PIDGains(kp=50.0, ki=500.0, kd=1.0, tf=0.005)
    model = Model(plant=PlantParams(umax=umax))
    k = np.arange(550)
    # wind up (+), swing through (-), a step towards zero whose derivative kick saturates u
    # against the error's sign, then small errors
    errors = np.select([k < 200, k < 350, k < 400], [0.05, -0.05, -0.001], 0.01 * np.sin(2 * np.pi * k * DT * 5))
    ctrl = CONTROLLERS["pid"]
    step = jax.jit(lambda s, e: ctrl.step(s, jnp.array([0.0, 0.0, 0.0, 0.0]), jnp.stack([e, 0.0, 0.0, 0.0]),
                                          g, model, DT))
    state = ctrl.init(g, model, F64)
    us, states = [], []
    for e in errors:
        state, u = step(state, jnp.asarray(e))
        us.append(float(u))
        states.append(np.asarray(state))
    us, states = np.array(us), np.array(states)
    u_ref, s_ref, frozen = np_pid(errors, g, umax, DT)
    np.testing.assert_allclose(us, u_ref, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(states, s_ref, rtol=1e-12, atol=1e-15)
    # the sequence exercises the anti-windup: a long saturated stretch, then integration resumes
    assert frozen.sum() > 50 and frozen[:200].any() and not frozen[-100:].any()
    integ = states[:, 0]
    prev = np.concatenate([[0.0], integ[:-1]])
    np.testing.assert_array_equal(integ[frozen], prev[frozen])
    sat_opposite = (np.abs(u_ref) >= umax) & (np.sign(errors) != np.sign(u_ref))
    assert sat_opposite.any()  # saturated but pulling out: integrates
    assert np.all(integ[sat_opposite] != prev[sat_opposite])
    # without anti-windup the integral at the end of the saturated stretch would be far larger
    assert np.sum(errors[:200]) * DT > 2 * integ[199]


# --- 6. tau_v = 0: the ideal valve -------------------------------------------------------------


def test_ideal_valve_sets_the_spool_to_the_command():
    """tau_v = 0: after a substep xv equals the held command exactly; tau_v > 0: the exact
    first-order response us + (xv0 - us) exp(-h/tau_v)."""
    rng = np.random.default_rng(9)
    n = 30
    x = np.stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.2, 0.2, n), rng.uniform(1e6, 6e6, n),
                  rng.uniform(1e6, 6e6, n), np.zeros(n), rng.uniform(-10, 10, n)], axis=1)
    us = rng.uniform(-10, 10, n)
    for tau, h in ((0.0, 1e-4), (0.0, 1e-7), (1e-3, 1e-4), (2e-5, 1e-4)):
        prm = Params(plant=PlantParams(tau_v=tau))
        xn = np.asarray(_substeps(jnp.asarray(x), jnp.asarray(us), 0.0, h, 0.0, prm))
        expect = us if tau == 0 else us + (x[:, 5] - us) * np.exp(-h / tau)
        if tau == 0:
            np.testing.assert_array_equal(xn[:, 5], us)
        else:
            np.testing.assert_allclose(xn[:, 5], expect, rtol=1e-13, atol=1e-14)
        assert np.all(np.isfinite(xn))


WFC_ADAPT = WFCGains(k1=50.0, k2s1=2000.0, k2s2=2000.0, k3s1=50.0, k3s2=50.0, kI=100.0, gamma1=0.1,
                     gamma2=0.01, G1=1e4, G2=1.0, G3=10.0, G4=1.0)


@pytest.mark.parametrize("ctrl,gains", [("pid", PIDGains()), ("bsc", BSCGains()), ("wfc", WFC_ADAPT)])
def test_ideal_valve_closed_loop_is_the_limit_of_a_fast_valve(ctrl, gains):
    """Clean sensors, 0.3 s: the run with tau_v = 0 is finite and agrees with tau_v = 1e-7 s, and the
    distance to runs with tau_v = 4e-5 and 2e-5 s shrinks with tau_v (the limit is continuous)."""
    sc = Scenario(amp=0.01, freq=1.0)

    def traj(tau):
        prm = Params(plant=PlantParams(tau_v=tau), sensors=SENSOR_PRESETS["clean"])
        tr, met = run(ctrl, gains, prm, sc)
        assert not bool(met.diverged)
        assert np.all(np.isfinite(tr))
        return tr

    t0 = traj(0.0)
    dist = {}
    for tau in (1e-7, 2e-5, 4e-5):
        dist[tau] = np.max(np.abs(traj(tau)[:, COL["y"]] - t0[:, COL["y"]]))
    assert dist[1e-7] <= 1e-12
    assert dist[2e-5] < dist[4e-5] < 1e-5, dist
    assert np.ptp(t0[:, COL["y"]]) > 1e-3  # the loop moved
