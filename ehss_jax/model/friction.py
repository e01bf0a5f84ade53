"""LuGre dynamic friction (MODEL.md section 1): Stribeck curve, bristle dynamics, force.

Every function here is the one the engine runs: the plant's substep
(:func:`ehss_jax.model.plant.lugre_rk4`) and the backstepping design model call them,
and the LuGre behaviour tests drive the same functions. They take :class:`LuGre`, the
per-run constants with the divisions done once (``1/vs``, ``1/sigma0``), because the
substep evaluates the curve four times per substep.

The bristle state obeys ``dz = v - a(v) z`` with ``a(v) = sigma0 |v| / gF(v)``. For a
frozen velocity this is linear in z with rate ``a``, which reaches 1e5..1e6 1/s when
sigma0 = 1e8 N/m, far beyond what an explicit step of 1e-4 s tolerates. The engine
therefore advances z with the exact solution for frozen v (:func:`z_relax`), which is
unconditionally stable, keeps ``|z| <= max(|z0|, gF/sigma0)`` and tends to the steady
state ``v/a`` when stiff.

References:
    C. Canudas de Wit, H. Olsson, K. J. Astrom, P. Lischinsky, "A new model for
    control of systems with friction", IEEE TAC 40(3), 1995.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .params import FrictionParams


class LuGre(NamedTuple):
    """LuGre constants of one run in the form the substep uses.

    ``lam`` is either traced data or a Python number; an integer-valued Python number is
    compiled in as a power by products (``SimConfig.stribeck_exponent``).
    """

    sigma0: Any
    sigma1: Any
    sigma2: Any
    Fc: Any
    dF: Any  # Fs - Fc
    inv_vs: Any
    lam: Any
    inv_sigma0: Any
    zb: Any  # the bristle bound max(Fs, Fc)/sigma0


def lugre(fr: FrictionParams, lam=None) -> LuGre:
    """:class:`LuGre` of ``fr``; ``lam``, when given, replaces ``fr.lam`` (e.g. by a constant)."""
    return LuGre(sigma0=fr.sigma0, sigma1=fr.sigma1, sigma2=fr.sigma2, Fc=fr.Fc, dF=fr.Fs - fr.Fc,
                 inv_vs=1.0 / fr.vs, lam=fr.lam if lam is None else lam, inv_sigma0=1.0 / fr.sigma0,
                 zb=z_bound(fr))


def z_bound(fr: FrictionParams):
    """max over v of gF(v)/sigma0 [m]: z starting inside stays inside."""
    return jnp.maximum(fr.Fs, fr.Fc) / fr.sigma0


def _safe_pow(r, lam):
    """``r**lam`` for r >= 0 with finite gradients at r = 0 (double-where guard)."""
    pos = r > 0
    rs = jnp.where(pos, r, 1.0)
    return jnp.where(pos, jnp.exp(lam * jnp.log(rs)), 0.0)


def stribeck(v, c: LuGre):
    """gF(v) = Fc + (Fs - Fc) exp(-(|v|/vs)^lam) [N]."""
    r = jnp.abs(v) * c.inv_vs
    if isinstance(c.lam, int | float) and float(c.lam).is_integer() and c.lam >= 1:
        rl = jax.lax.integer_pow(r, int(c.lam))  # a static exponent: products, no exp/log
    else:
        rl = _safe_pow(r, c.lam)
    return c.Fc + c.dF * jnp.exp(-rl)


def bristle(v, c: LuGre):
    """(a, zss) at velocity v: the decay rate a = sigma0 |v| / gF [1/s] of ``dz = v - a z`` and its
    steady state zss = v/a [m].

    ``zss = sign(v) gF / sigma0`` needs no division by a, so it is exact at v = 0.
    """
    g = stribeck(v, c)
    return c.sigma0 * jnp.abs(v) / jnp.maximum(g, 1e-12), jnp.sign(v) * g * c.inv_sigma0


def force(v, z, a, c: LuGre):
    """Ff = sigma0 z + sigma1 dz + sigma2 v [N] with dz = v - a z (``a`` from :func:`bristle`)."""
    return c.sigma0 * z + c.sigma1 * (v - a * z) + c.sigma2 * v


def steady_state_force(v, c: LuGre):
    """Ff_ss(v) = gF(v) sign(v) + sigma2 v [N] (the Stribeck curve)."""
    return stribeck(v, c) * jnp.sign(v) + c.sigma2 * v


def z_relax(z0, zss, e):
    """Frozen-velocity bristle state after a time s: ``z0 - e (zss - z0)`` with ``e = expm1(-a s)``.

    The exact solution of ``dz = v - a z`` for frozen v, written with the steady state
    ``zss`` instead of ``v`` and ``a``: no division by a, so it is exact at v = 0, and a
    convex combination of z0 and zss, so it is stable for any stiffness. The substep
    derives the full step's ``e`` from the half step's (``expm1(-2x) = e (e + 2)``).
    """
    return z0 - e * (zss - z0)
