"""Reference trajectories with position and three analytic derivatives.

The paper's backstepping design needs x1d to be three times continuously
differentiable (dalpha2 uses the third derivative), so every reference returns
``[x1d, dx1d, ddx1d, dddx1d]`` from closed forms, never from finite differences.
"""

from __future__ import annotations

import jax.numpy as jnp

from .params import Scenario

TWO_PI = 2.0 * jnp.pi


def sine(t, amp, freq):
    """amp*sin(2 pi freq t) and its first three time derivatives."""
    w = TWO_PI * freq
    s, c = jnp.sin(w * t), jnp.cos(w * t)
    return jnp.stack([amp * s, amp * w * c, -amp * w * w * s, -amp * w * w * w * c])


def reference(t, sc: Scenario):
    """The scenario's reference ``offset + sine(amp, freq) + sine(amp2, freq2)``.

    Returns:
        array (4,): position [m], velocity [m/s], acceleration [m/s^2], jerk [m/s^3].
    """
    r = sine(t, sc.amp, sc.freq) + sine(t, sc.amp2, sc.freq2)
    return r.at[0].add(sc.offset)
