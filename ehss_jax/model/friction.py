"""LuGre dynamic friction: Stribeck curve, bristle dynamics, force, stiff-safe update.

The bristle state obeys ``dz = v - a(v) z`` with ``a(v) = sigma0 |v| / gF(v)``. For a
frozen velocity this is linear in z with rate ``a``, which reaches 1e5..1e6 1/s when
sigma0 = 1e8 N/m, far beyond what an explicit step of 1e-4 s tolerates. The engine
therefore advances z with the exact solution for frozen v (exponential time
differencing, :func:`z_advance`), which is unconditionally stable, keeps
``|z| <= max(|z0|, gF/sigma0)`` and tends to the steady state ``v/a`` when stiff.

References:
    C. Canudas de Wit, H. Olsson, K. J. Astrom, P. Lischinsky, "A new model for
    control of systems with friction", IEEE TAC 40(3), 1995.
"""

from __future__ import annotations

import jax.numpy as jnp

from .params import FrictionParams


def _safe_pow(r, lam):
    """``r**lam`` for r >= 0 with finite gradients at r = 0 (double-where guard)."""
    pos = r > 0
    rs = jnp.where(pos, r, 1.0)
    return jnp.where(pos, jnp.exp(lam * jnp.log(rs)), 0.0)


def stribeck(v, fr: FrictionParams):
    """gF(v) = Fc + (Fs - Fc) exp(-(|v|/vs)^lam) [N]."""
    return fr.Fc + (fr.Fs - fr.Fc) * jnp.exp(-_safe_pow(jnp.abs(v) / fr.vs, fr.lam))


def bristle_rate(v, fr: FrictionParams):
    """a(v) = sigma0 |v| / gF(v) [1/s], the decay rate of z for frozen v."""
    return fr.sigma0 * jnp.abs(v) / jnp.maximum(stribeck(v, fr), 1e-12)


def bristle_derivative(v, z, fr: FrictionParams):
    """dz/dt = v - sigma0 |v| z / gF(v) [m/s]."""
    return v - bristle_rate(v, fr) * z


def force(v, z, fr: FrictionParams):
    """Ff = sigma0 z + sigma1 dz + sigma2 v [N]."""
    return fr.sigma0 * z + fr.sigma1 * bristle_derivative(v, z, fr) + fr.sigma2 * v


def steady_state_force(v, fr: FrictionParams):
    """Ff_ss(v) = gF(v) sign(v) + sigma2 v [N] (the Stribeck curve)."""
    return stribeck(v, fr) * jnp.sign(v) + fr.sigma2 * v


def z_bound(fr: FrictionParams):
    """max over v of gF(v)/sigma0 [m]: z starting inside stays inside."""
    return jnp.maximum(fr.Fs, fr.Fc) / fr.sigma0


def phi1(x):
    """(exp(x) - 1)/x, accurate and with finite gradients at and near x = 0."""
    small = jnp.abs(x) < 1e-3
    xs = jnp.where(small, 1.0, x)
    series = 1.0 + x * (0.5 + x * (1.0 / 6.0 + x / 24.0))
    return jnp.where(small, series, jnp.expm1(xs) / xs)


def z_advance(z0, v, a, h):
    """Exact z(h) of ``dz = v - a z`` from z0 for frozen v and a >= 0.

    Written as ``z0 + h phi1(-a h) (v - a z0)``: a convex combination of z0 and the
    steady state v/a, so it is stable for any stiffness and reduces to an Euler
    step when a h is small.
    """
    return z0 + h * phi1(-a * h) * (v - a * z0)


def z_relax(z0, zss, e):
    """Frozen-velocity bristle state after a time s: ``z0 - e (zss - z0)``, ``e = expm1(-a s)``.

    The same exact solution as :func:`z_advance`, written with the steady state
    ``zss = v/a = sign(v) gF/sigma0`` instead of ``v`` and ``a``: no division by a, so it
    is exact at v = 0, and the plant derives the full step's ``e`` from the half step's.
    """
    return z0 - e * (zss - z0)
