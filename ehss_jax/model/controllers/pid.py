"""PID with a first-order filtered derivative and conditional-integration anti-windup.

State ``[integral of e, filtered de/dt, previous e]``.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..params import Model, PIDGains


def init(gains: PIDGains, model: Model, dtype):
    return jnp.zeros(3, dtype=dtype)


def step(state, meas, ref, gains: PIDGains, model: Model, dt):
    integ, d_f, e_prev = state[0], state[1], state[2]
    e = ref[0] - meas[0]
    # Backward-Euler low-pass of the raw difference; tf = 0 gives the raw difference.
    d_f = d_f + dt / (gains.tf + dt) * ((e - e_prev) / dt - d_f)
    u = gains.kp * e + gains.ki * integ + gains.kd * d_f
    # Integrate only while unsaturated, or when the error pulls out of saturation.
    umax = model.plant.umax
    free = (jnp.abs(u) < umax) | (jnp.sign(e) != jnp.sign(u))
    integ = integ + jnp.where(free, e * dt, 0.0)
    return jnp.stack([integ, d_f, e]), u
