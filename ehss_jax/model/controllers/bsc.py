"""Traditional backstepping (the paper's BSC baseline): no friction model, no adaptation.

e1 = x1 - x1d, x2eq = dx1d - k1 e1, e2 = x2 - x2eq,
alpha2 = m dx2eq + th3 x2 - k2 e2, e3 = x3 - alpha2, u = (f3 + dalpha2 - k3 e3)/g3,
with th3 = sigma1 + sigma2 + B nominal. ``dalpha2`` is the forward-mode derivative of
alpha2 along (dx1 = x2, dx2 = model acceleration, reference derivatives).
The controller is stateless (its state array is a dummy of length 1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import design_model as dm
from ..params import BSCGains, Model


def init(gains: BSCGains, model: Model, dtype):
    return jnp.zeros(1, dtype=dtype)


def alpha2(x1, x2, r0, r1, r2, gains: BSCGains, model: Model):
    e1 = x1 - r0
    x2eq = r1 - gains.k1 * e1
    dx2eq = r2 - gains.k1 * (x2 - r1)
    e2 = x2 - x2eq
    return model.plant.m * dx2eq + dm.theta3(model) * x2 - gains.k2 * e2


def step(state, meas, ref, gains: BSCGains, model: Model, dt):
    x1, x2, P1, P2 = meas[0], meas[1], meas[2], meas[3]
    x3 = dm.force(P1, P2, model)
    dx2 = (x3 - dm.theta3(model) * x2) / model.plant.m
    a2, da2 = jax.jvp(
        lambda a, b, c, d, e: alpha2(a, b, c, d, e, gains, model),
        (x1, x2, ref[0], ref[1], ref[2]),
        (x2, dx2, ref[1], ref[2], ref[3]),
    )
    e3 = x3 - a2
    u = dm.invert(dm.f3(x1, x2, P1, P2, model) + da2 - gains.k3 * e3, x1, P1, P2, model)
    return state, u
