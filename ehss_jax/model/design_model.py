"""The design model shared by both backstepping controllers (MODEL.md section 3, paper eq. 8).

``x3 = A1 P1 - A2 P2`` is the hydraulic force; ``dx3 = g3 u - f3`` with the
controller's nominal parameters and the measured pressures.
"""

from __future__ import annotations

import jax.numpy as jnp

from .params import Model
from .plant import valve_roots


def force(P1, P2, model: Model):
    """x3 = A1 P1 - A2 P2 [N]."""
    return model.plant.A1 * P1 - model.plant.A2 * P2


def volumes(x1, model: Model):
    p = model.plant
    vmin = 1e-3 * jnp.minimum(p.V01, p.V02)
    return jnp.maximum(p.V01 + p.A1 * x1, vmin), jnp.maximum(p.V02 - p.A2 * x1, vmin)


def f3(x1, x2, P1, P2, model: Model):
    """f3 = (A1^2/V1 + A2^2/V2) beta x2 + (A1/V1 + A2/V2) beta Ct (P1 - P2) [N/s]."""
    p = model.plant
    V1, V2 = volumes(x1, model)
    return (p.A1**2 / V1 + p.A2**2 / V2) * p.beta * x2 + (p.A1 / V1 + p.A2 / V2) * p.beta * p.Ct * (P1 - P2)


def g3(x1, P1, P2, sign_pos, model: Model):
    """g3 = (A1 R1/V1 + A2 R2/V2) kq beta [N/(s V)] for the spool sign ``sign_pos``."""
    p = model.plant
    V1, V2 = volumes(x1, model)
    R1, R2 = valve_roots(P1, P2, sign_pos, p)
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
