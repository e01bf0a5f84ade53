"""Integral adaptive backstepping with LuGre friction compensation ("w/FC", paper eqs. 9-38).

State ``[th1, th2, th3, th4, z1, z2, ie1]``: parameter estimates
``theta = [sigma0, sigma1, sigma1 + sigma2 + B, dn]``, the two bristle observers
(z1 for the sigma0 term, z2 for the sigma1 term) and the integral of e1.

Design model: ``m dx2 = x3 - th1 z + th2 h z - th3 x2 - th4`` with
``h = |x2|/g(x2)``, ``g = alpha0 + alpha1 exp(-(x2/vs)^2)``, |x2| replaced by the
smooth ``sqrt(x2^2 + eps^2)``. Signs follow MODEL.md so that the Lyapunov cross
terms cancel. ``dalpha2c`` is the forward-mode derivative (``jax.jvp``) of alpha2
along ``(x2, dx2^, dth^, dz1^, dz2^, e1)`` and the reference derivatives; no
partial derivative is written by hand. Projection in discrete time: Euler update,
then clip to the bounds,
with dalpha2c fed the projected (actual) rates.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import design_model as dm
from ..params import Model, WFCGains


def theta_bounds(gains: WFCGains, model: Model):
    nom = dm.theta_nominal(model)
    lo = jnp.concatenate([gains.th_lo * nom[:3], -jnp.reshape(gains.th4_max, (1,))])
    hi = jnp.concatenate([gains.th_hi * nom[:3], jnp.reshape(gains.th4_max, (1,))])
    return lo, hi


def at_bound(state, gains: WFCGains, model: Model):
    """(4,) booleans: theta^_i sits at its lower or upper projection bound (the clip was active)."""
    lo, hi = theta_bounds(gains, model)
    th = state[:4]
    return (th <= lo) | (th >= hi)


def init(gains: WFCGains, model: Model, dtype):
    th = dm.theta_nominal(model)
    return jnp.concatenate([th, jnp.zeros(3, dtype=th.dtype)]).astype(dtype)


def alpha2(x1, x2, th, z1, z2, ie1, r0, r1, r2, gains: WFCGains, model: Model):
    """Virtual force alpha2 (eq. 22) and the velocity error e2."""
    e1 = x1 - r0
    x2eq = r1 - gains.k1 * e1 - gains.kI * ie1
    dx2eq = r2 - gains.k1 * (x2 - r1) - gains.kI * e1
    e2 = x2 - x2eq
    h = dm.h(x2, gains.abs_eps, model)
    a2 = (
        th[0] * z1 - th[1] * h * z2 + th[2] * x2 + th[3]
        + model.plant.m * dx2eq - (gains.k2s1 + gains.k2s2) * e2
    )
    return a2, e2


def step(state, meas, ref, gains: WFCGains, model: Model, dt):
    terms = step_terms(state, meas, ref, gains, model, dt)
    return terms["state"], terms["u"]


def step_terms(state, meas, ref, gains: WFCGains, model: Model, dt):
    """One controller step, returning its intermediate terms (for tests and diagnostics).

    Returns:
        dict with ``state`` (next), ``u``, ``alpha2``, ``dalpha2c``, ``e2``, ``e3``,
        ``dx2_hat`` and ``rates`` (projected d/dt of theta^, z1^, z2^).
    """
    x1, x2, P1, P2 = meas[0], meas[1], meas[2], meas[3]
    th, z1, z2, ie1 = state[:4], state[4], state[5], state[6]
    m = model.plant.m
    x3 = dm.force(P1, P2, model)
    h = dm.h(x2, gains.abs_eps, model)
    e1 = x1 - ref[0]

    def a2_fn(x1_, x2_, th_, z1_, z2_, ie1_, r0, r1, r2):
        return alpha2(x1_, x2_, th_, z1_, z2_, ie1_, r0, r1, r2, gains, model)[0]

    primals = (x1, x2, th, z1, z2, ie1, ref[0], ref[1], ref[2])
    a2, e2 = alpha2(*primals, gains, model)
    zero = jnp.zeros_like(x2)
    # d(alpha2)/d(x2), for the tuning function phi3.
    _, da2_dx2 = jax.jvp(a2_fn, primals, (zero, 1.0 + zero, jnp.zeros_like(th), zero, zero, zero, zero, zero, zero))

    dz1 = x2 - h * z1 - gains.gamma1 * e2
    dz2 = x2 - h * z2 + gains.gamma2 * h * e2
    phi2 = jnp.stack([-z1, h * z2, -x2, -1.0 + zero])
    phi3 = -(da2_dx2 / m) * phi2
    e3 = x3 - a2
    G = jnp.stack([gains.G1, gains.G2, gains.G3, gains.G4])
    dth = G * (phi2 * e2 + phi3 * e3)
    dx2_hat = (x3 - th[0] * z1 + th[1] * h * z2 - th[2] * x2 - th[3]) / m

    # Discrete projection: Euler step, then clip. dalpha2c must see the rates the
    # estimates actually move at; the unprojected rate at a bound would inject a
    # derivative of a motion that never happens.
    lo, hi = theta_bounds(gains, model)
    zm = dm.z_max(model)
    th_new = jnp.clip(th + dt * dth, lo, hi)
    z1_new = jnp.clip(z1 + dt * dz1, -zm, zm)
    z2_new = jnp.clip(z2 + dt * dz2, -zm, zm)
    rates = ((th_new - th) / dt, (z1_new - z1) / dt, (z2_new - z2) / dt)

    _, da2c = jax.jvp(a2_fn, primals, (x2, dx2_hat) + rates + (e1, ref[1], ref[2], ref[3]))
    numerator = dm.f3(x1, x2, P1, P2, model) + da2c - (gains.k3s1 + gains.k3s2) * e3
    u = dm.invert(numerator, x1, P1, P2, model)
    new_state = jnp.concatenate([th_new, jnp.stack([z1_new, z2_new, ie1 + dt * e1])])
    return dict(state=new_state, u=u, alpha2=a2, dalpha2c=da2c, e2=e2, e3=e3, dx2_hat=dx2_hat, rates=rates)
