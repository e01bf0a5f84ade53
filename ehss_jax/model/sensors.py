"""Sampling, quantisation, noise and the velocity estimate (MODEL.md section 2).

Noise is drawn from standard normals supplied by the loop (one ``jax.random`` key
per sample, folded from the variation's key), so a run is a pure function of its
parameters and key.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .params import SensorParams

TWO_PI = 2.0 * jnp.pi


def quantise(y, q):
    """Round y to a multiple of q (q = 0: no quantisation).

    The rounding is a straight-through estimator: forward values are exactly
    quantised, while gradients pass as if the quantiser were the identity (the
    true derivative of rounding is zero almost everywhere, which would cut every
    feedback path out of a gradient).
    """
    pos = q > 0
    qs = jnp.where(pos, q, 1.0)
    yq = jnp.where(pos, qs * jnp.round(y / qs), y)
    return y + jax.lax.stop_gradient(yq - y)


def quantiser_as_noise(s: SensorParams) -> SensorParams:
    """The sensors with the position quantiser replaced by its additive-noise model.

    A quantiser of step q whose input crosses many levels adds an error that is nearly
    white and uniform on [-q/2, q/2] (Widrow's model), variance q^2/12; here it joins the
    position noise, drawn from the same normals. Not a model the engine simulates: tune's
    method gradient differentiates it (``tune.quantiser = "noise"``), because the pathwise
    derivative of the quantised loop, straight-through or not, measures level crossings that
    move with every 1e-5 of a gain (benchmarks/RESULTS.md, session 17).
    """
    return s._replace(pos_quant=jnp.zeros_like(s.pos_quant),
                      pos_noise=jnp.sqrt(s.pos_noise * s.pos_noise + s.pos_quant * s.pos_quant / 12.0))


def measure(x, ym_prev, v_f, noise, s: SensorParams, dt):
    """Sample the plant.

    Args:
        x: plant state (6,).
        ym_prev: previous measured position [m].
        v_f: previous filtered velocity estimate [m/s].
        noise: standard normals (3,): position, P1, P2.
        s: sensor parameters.
        dt: sample period [s].

    Returns:
        (meas, ym, v_f): ``meas = [x1, x2, P1, P2]`` and the updated filter states.
    """
    ym = quantise(x[0] + s.pos_noise * noise[0], s.pos_quant)
    a = jnp.exp(-TWO_PI * s.vel_cutoff * dt)
    v_f = a * v_f + (1.0 - a) * (ym - ym_prev) / dt
    x2 = jnp.where(s.vel_filtered > 0.5, v_f, x[1])
    P1 = x[2] + s.p_noise * noise[1]
    P2 = x[3] + s.p_noise * noise[2]
    return jnp.stack([ym, x2, P1, P2]), ym, v_f
