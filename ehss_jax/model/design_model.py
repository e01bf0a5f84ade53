"""The design model shared by both backstepping controllers (MODEL.md section 3, paper eq. 8).

``x3 = A1 P1 - A2 P2`` is the hydraulic force; ``dx3 = g3 u - f3`` with the
controller's nominal parameters and the measured pressures. The mechanical part is
``m dx2 = x3 - th1 z + th2 h z - th3 x2 - th4 - d~`` with ``theta = [sigma0, sigma1,
sigma1 + sigma2 + B, dn]`` and ``h(x2) = |x2|/g(x2)``, ``g = gF/sigma0`` the nominal
Stribeck curve scaled to a bristle deflection (``alpha0 + alpha1 exp(-(x2/vs)^2)``).

The chamber volumes, orifice roots and Stribeck curve are the truth plant's own
functions evaluated at the nominal parameters: the design model differs from the truth
in what it leaves out (valve dynamics, the bristle state), not in how it writes a term.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import friction as fr_mod
from .params import Model
from .plant import chamber_volumes, min_volume, valve_roots

# MODEL.md writes the design model's Stribeck curve with the exponent 2.
DESIGN_EXPONENT = 2


def force(P1, P2, model: Model):
    """x3 = A1 P1 - A2 P2 [N]."""
    return model.plant.A1 * P1 - model.plant.A2 * P2


def volumes(x1, model: Model):
    p = model.plant
    return chamber_volumes(x1, p.V01, p.V02, p.A1, p.A2, min_volume(p.V01, p.V02))


def f3(x1, x2, P1, P2, model: Model):
    """f3 = (A1^2/V1 + A2^2/V2) beta x2 + (A1/V1 + A2/V2) beta Ct (P1 - P2) [N/s]."""
    p = model.plant
    V1, V2 = volumes(x1, model)
    return (p.A1**2 / V1 + p.A2**2 / V2) * p.beta * x2 + (p.A1 / V1 + p.A2 / V2) * p.beta * p.Ct * (P1 - P2)


def g3(x1, P1, P2, sign_pos, model: Model):
    """g3 = (A1 R1/V1 + A2 R2/V2) kq beta [N/(s V)] for the spool sign ``sign_pos``."""
    p = model.plant
    V1, V2 = volumes(x1, model)
    R1, R2 = valve_roots(P1, P2, sign_pos, p.Ps, p.Pr)
    return (p.A1 * R1 / V1 + p.A2 * R2 / V2) * p.kq * p.beta


def invert(numerator, x1, P1, P2, model: Model):
    """u solving g3(sign u) u = numerator.

    g3 > 0 on both branches, so sign(u) = sign(numerator) and the branch follows
    from the numerator; g3 is floored so that pressures at a supply/return rail
    give a large but finite command rather than a division by zero.
    """
    pos = numerator >= 0
    g = g3(x1, P1, P2, pos, model)
    floor = 1e-3 * model.plant.kq * model.plant.beta * model.plant.A1 / model.plant.V01 * jnp.sqrt(model.plant.Ps)
    return numerator / jnp.maximum(g, floor)


def theta3(model: Model):
    """th3 = sigma1 + sigma2 + B [N s/m], the lumped viscous coefficient of the design model."""
    return model.friction.sigma1 + model.friction.sigma2 + model.plant.B


def theta_nominal(model: Model):
    """theta = [sigma0, sigma1, sigma1 + sigma2 + B, dn = 0] at the nominal parameters (shape (4,))."""
    f = model.friction
    zero = jnp.zeros_like(jnp.asarray(f.sigma0))
    return jnp.stack([f.sigma0 + zero, f.sigma1 + zero, theta3(model) + zero, zero])


def g(x2, model: Model):
    """g(x2) = alpha0 + alpha1 exp(-(x2/vs)^2) = gF(x2)/sigma0 [m], alpha0 = Fc/sigma0, alpha1 = (Fs-Fc)/sigma0."""
    c = fr_mod.lugre(model.friction, lam=DESIGN_EXPONENT)
    return fr_mod.stribeck(x2, c) * c.inv_sigma0


def smooth_abs(x, eps):
    """sqrt(x^2 + eps^2): the continuous |x| of the paper's "continuous approximation" (finite gradients)."""
    return jnp.sqrt(x * x + eps * eps)


def h(x2, eps, model: Model):
    """h(x2) = |x2| / g(x2) [1/s] with |x2| ~ sqrt(x2^2 + eps^2)."""
    return smooth_abs(x2, eps) / g(x2, model)


def z_max(model: Model):
    """alpha0 + alpha1 = Fs/sigma0 [m]: the bound of the bristle observers (g's maximum)."""
    return model.friction.Fs / model.friction.sigma0
