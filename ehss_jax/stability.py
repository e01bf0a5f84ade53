"""Frozen-time linear stability of the closed loop along the reference.

A loop that oscillates, chatters or sits near instability has time-domain sensitivities
that grow like exp(growth * t) and point nowhere useful (benchmarks/RESULTS.md, issue 12).
Its linearisation does not: the growth rate of the linearised loop is a smooth function
of the gains even where the simulated loss is rough. This module measures it.

At ``n_points`` times along the reference the plant is put in the state that tracks it
exactly (:func:`ehss_jax.model.plant.tracking_state`), the controller in the state it
reaches when fed those exact measurements from t = 0, and the sensors' memories accordingly.
The loop's own sample map (:func:`ehss_jax.simulate.control_sample` and the plant's
substeps) is differentiated with respect to the whole loop state there, with three
changes that make it the map of a linear design question:

* the valve does not saturate (a saturated linearisation has no loop gain and would
  pass any design for stable);
* the sensors are noise-free (the quantiser's derivative is the identity already);
* the random load is off.

The growth rate of sample map J is ``rate * log(spectral radius of J)`` [1/s]. The
eigenvalues come from the eigensolver; the derivative is that of the dominant eigenvalue,
``w^T dJ v / w^T v`` with its right and left eigenvectors (a custom JVP: the solver's own
derivative involves every eigenvector and is NaN as soon as any two eigenvalues coincide,
as the zero ones of a sample map do). Along the reference, ``dJ v`` is the map's second
derivative along v and the gains' tangent, so the whole Jacobian is never differentiated
(:func:`growth_rates`). A state that the sample leaves exactly as it is (a
dummy controller state, an estimate pinned at its projection bound) contributes the
eigenvalue 1 whatever the gains; its row and column are removed first.

Assumptions, stated so a user can judge the number:

* frozen time: each point's linearisation is treated as if it held; the loop between
  points is not analysed (a slowly varying loop whose frozen linearisations are all
  stable is stable, a rapidly switching one need not be);
* the operating points follow the reference exactly, whatever the gains: they measure
  whether the design can hold the plant on the reference, not where a poor design goes.
  So they depend on the gains only through the controller's own state (w/FC's estimates),
  which is held fixed in the derivative.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from .model import plant as plant_mod
from .model.controllers import CONTROLLERS
from .model.params import Model, Params, Scenario, SimConfig, cast
from .model.references import reference
from .simulate import control_sample, dtype_of


def _loop(controller, gains, params: Params, scenario: Scenario, model: Model, config: SimConfig):
    """(sample map, x0-like loop state): ``f(X, t) -> X`` with ``X = (x, cs, ym_prev, vf, u_prev)``."""
    ctrl = CONTROLLERS[controller]
    dtype = dtype_of(config)
    T = 1.0 / config.rate
    n = config.substeps
    m = params.plant.m * scenario.mass_factor
    coef = plant_mod.coefficients(params, m, jnp.asarray(T / n, dtype), lam=config.stribeck_exponent)
    zeros = jnp.zeros(4, dtype)

    def f(X, t):
        x, cs, ym_prev, vf, u_prev = X
        _, ym, vf, _, cs_new, u, _, u_app = control_sample(ctrl, x, cs, ym_prev, vf, u_prev, zeros, t, gains,
                                                           params, scenario, model, T)
        x_new = plant_mod.advance(x, u_app, t, jnp.zeros((), dtype), coef, n)  # no saturation
        return (x_new, cs_new, ym, vf, u)

    return f


def operating_points(controller: str, gains, params: Params, scenario: Scenario, model: Model | None = None,
                     config: SimConfig = SimConfig(), n_points: int = 50):
    """Loop states on the reference at ``n_points`` evenly spaced samples of the horizon.

    Returns ``(X, k)``: flattened loop states (n_points, dim) and their sample indices.
    The controller runs over the exact measurements of the reference from t = 0 (so
    adaptive estimates and integrators are where exact tracking leaves them); the result
    carries no derivative.
    """
    ctrl = CONTROLLERS[controller]
    dtype = dtype_of(config)
    model = Model() if model is None else model
    gains, params, scenario, model = cast((gains, params, scenario, model), dtype)
    T = 1.0 / config.rate
    m = params.plant.m * scenario.mass_factor
    every = max(1, config.n_steps // n_points)

    def state(k):
        t = k.astype(dtype) * T
        return plant_mod.tracking_state(reference(t, scenario), t, params, m)

    x_prev = state(jnp.int32(-1))

    def body(carry, _):
        cs, x_prev, u_prev, k = carry
        x = state(k)
        meas = jnp.stack([x[0], x[1], x[2], x[3]])
        ref = reference(k.astype(dtype) * T, scenario)
        cs_new, u = ctrl.step(cs, meas, ref, gains, model, T)
        u = jnp.where(jnp.isfinite(u), u, 0.0)
        X = (x, cs, x_prev[0], x_prev[1], u_prev)
        return (cs_new, x, u, k + 1), ravel_pytree(X)[0]

    def block(carry, _):  # only the points are kept: memory does not grow with the horizon
        carry, Xs = jax.lax.scan(body, carry, None, length=every)
        return carry, Xs[0]

    cs0 = ctrl.init(gains, model, dtype)
    carry0 = (cs0, x_prev, jnp.zeros((), dtype), jnp.int32(0))
    _, Xs = jax.lax.scan(block, jax.lax.stop_gradient(carry0), None, length=n_points)
    k = jnp.arange(n_points, dtype=jnp.int32) * every
    return jax.lax.stop_gradient(Xs), k


# A stability-informed gradient, which calls the CPU eigensolver here, hung with both host
# devices idle when it ran on two CPU devices at once, partitioned by GSPMD or as two programs
# dispatched together; the pathwise gradient did not (benchmarks/RESULTS.md, session 24; the
# cause is not pinned down). Tuning runs it on one device; a change that spreads it over
# devices must rule this out first.
@jax.custom_jvp
def _log_radius(J):
    lam = jnp.linalg.eigvals(J)
    return jnp.log(jnp.max(jnp.abs(lam)) + jnp.finfo(J.dtype).tiny)


def _dominant(J):
    """``(log|lambda|, q, v, w)`` of J's dominant eigenvalue lambda: its right and left
    eigenvectors (``J v = lambda v``, ``w^T J = lambda w^T``) and q, with which the
    first-order perturbation of a simple eigenvalue, ``d lambda = w^T dJ v / w^T v``, gives
    ``d log|lambda| = Re(q w^T dJ v)``. (A complex pair's two members have the same modulus
    and the same derivative of it.) q is 0 where the dominant eigenvalue is defective or
    repeated (``w^T v = 0``): no derivative exists there, so it contributes none."""
    # one LAPACK call for both sets of eigenvectors, paired by index (half the price of a second
    # decomposition of J^T, whose eigenvalues had to be matched to J's by distance). LAPACK's left
    # eigenvector u has u^H J = lambda u^H, so w = conj(u) is J^T's right one.
    lam, U, V = jax.lax.linalg.eig(J, compute_left_eigenvectors=True, compute_right_eigenvectors=True)
    i = jnp.argmax(jnp.abs(lam))
    lm, v, w = lam[i], V[:, i], jnp.conj(U[:, i])
    den = w @ v
    a = jnp.abs(lm)
    tiny = jnp.finfo(J.dtype).tiny
    ok = jnp.isfinite(den) & (jnp.abs(den) > 1e-10)
    q = jnp.where(ok, jnp.conj(lm) / jnp.where(ok, den, 1.0), 0.0) / (a * a + tiny)
    return jnp.log(a + tiny).astype(J.dtype), q, v, w


def _re_q_wdv(q, w, dvr, dvi, dtype):
    """Re(q w^T (dvr + i dvi)) in real arithmetic, so that it stays linear in the tangents and
    transposes (reverse mode)."""
    wr, wi = jnp.real(w).astype(dtype), jnp.imag(w).astype(dtype)
    pr = wr @ dvr - wi @ dvi
    pi = wr @ dvi + wi @ dvr
    return jnp.real(q).astype(dtype) * pr - jnp.imag(q).astype(dtype) * pi


@_log_radius.defjvp
def _log_radius_jvp(primals, tangents):
    (J,), (dJ,) = primals, tangents
    lr, q, v, w = _dominant(J)
    vr, vi = jnp.real(v).astype(J.dtype), jnp.imag(v).astype(J.dtype)
    return lr, _re_q_wdv(q, w, dJ @ vr, dJ @ vi, J.dtype)


def _conditioned(J):
    """``(Jb, d, kept)``: J with its frozen states removed and balanced, ``Jb = D^-1 J D``,
    D = diag(d); ``kept`` marks the states not removed.

    Rows that are exactly unit vectors (states the sample leaves unchanged) contribute the
    eigenvalue 1 whatever the gains; their rows and columns are zeroed. A loop's states
    differ by decades in scale (m, Pa, V), so a diagonal similarity (not differentiated; it
    keeps the eigenvalues) conditions the eigenvectors.
    """
    n = J.shape[0]
    frozen = jnp.all(J == jnp.eye(n, dtype=J.dtype), axis=1)
    J = jnp.where(frozen[:, None] | frozen[None, :], 0.0, J)
    d = jax.lax.stop_gradient(_balance(J))
    return J * (d[None, :] / d[:, None]), d, ~frozen


def log_spectral_radius(J):
    """log of J's spectral radius, its derivative that of the dominant eigenvalue (module docstring).

    Rows that are exactly unit vectors (states the sample leaves unchanged) are removed
    first. The derivative is zero where the dominant eigenvalue is defective (no derivative
    exists there).
    """
    return _log_radius(_conditioned(J)[0])


def _balance(A, iters=8):
    """Osborne's diagonal balancing: d with row and column sums of |D^-1 A D| off the diagonal equal."""
    n = A.shape[0]
    off = jnp.abs(A) * (1.0 - jnp.eye(n, dtype=A.dtype))

    def it(d, _):
        M = off * (d[None, :] / d[:, None])
        r, c = jnp.sum(M, axis=1), jnp.sum(M, axis=0)
        ok = (r > 0) & (c > 0)
        f = jnp.where(ok, jnp.sqrt(jnp.where(ok, r, 1.0) / jnp.where(ok, c, 1.0)), 1.0)
        return d * jnp.clip(f, 1e-4, 1e4), None

    d, _ = jax.lax.scan(it, jnp.ones(n, A.dtype), None, length=iters)
    return d


def _flat_map(controller: str, config: SimConfig, args, X, t):
    """The sample map on the flattened loop state: ``X -> X'`` at time t, ``args`` =
    (gains, params, scenario, model) already cast to the run's dtype."""
    gains, params, scenario, model = args
    ctrl = CONTROLLERS[controller]
    dtype = dtype_of(config)
    X0 = (jnp.zeros(6, dtype), ctrl.init(gains, model, dtype), jnp.zeros((), dtype), jnp.zeros((), dtype),
          jnp.zeros((), dtype))
    _, unravel = ravel_pytree(X0)
    f = _loop(controller, gains, params, scenario, model, config)
    return ravel_pytree(f(unravel(X), t))[0]


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _point_log_radius(controller, config, args, X, t):
    """log spectral radius of the sample map's Jacobian in X at one operating point."""
    J = jax.jacfwd(_flat_map, argnums=3)(controller, config, args, X, t)
    return log_spectral_radius(J)


@_point_log_radius.defjvp
def _point_log_radius_jvp(controller, config, primals, tangents):
    # d log|lambda| = Re(q w^T dJ v) needs dJ only along the dominant eigenvector: the second
    # derivative of the map along (v, tangent), one nested tangent per part of v, not the
    # derivative of the whole Jacobian (one tangent per state, each differentiated again).
    args, X, t = primals
    J = jax.jacfwd(_flat_map, argnums=3)(controller, config, args, X, t)
    Jb, d, kept = _conditioned(J)
    lr, q, vb, wb = _dominant(Jb)
    # back from the balanced coordinates (Jb = D^-1 J D): J's eigenvectors are D vb and D^-1 wb.
    # A removed state's entries are zero (up to rounding: its row and column of Jb are, and lambda is
    # not), as the removal makes its part of dJ.
    v, w = jnp.where(kept, vb * d, 0.0), jnp.where(kept, wb / d, 0.0)
    dtype = J.dtype
    vr, vi = jnp.real(v).astype(dtype), jnp.imag(v).astype(dtype)

    def along_v(a, x, tt):
        fx = lambda y: _flat_map(controller, config, a, y, tt)
        return jax.jvp(fx, (x,), (vr,))[1], jax.jvp(fx, (x,), (vi,))[1]

    _, (dvr, dvi) = jax.jvp(along_v, primals, tangents)
    return lr, _re_q_wdv(q, w, dvr, dvi, dtype)


def growth_rates(controller: str, gains, params: Params, scenario: Scenario, model: Model | None,
                 config: SimConfig, X, k):
    """Growth rate [1/s] of the frozen linearised loop at each operating point (X, k).

    Differentiable with respect to ``gains`` (the operating points are held).
    """
    dtype = dtype_of(config)
    model = Model() if model is None else model
    args = cast((gains, params, scenario, model), dtype)
    T = 1.0 / config.rate
    return jax.vmap(lambda Xf, kk: _point_log_radius(controller, config, args, Xf, kk.astype(dtype) * T))(X, k) \
        * config.rate


def loop_growth(controller: str, gains, params: Params, scenario: Scenario, model: Model | None = None,
                config: SimConfig = SimConfig(), n_points: int = 50):
    """The mean frozen growth rate [1/s] over ``n_points`` along the reference: < 0 is stable.

    One number per closed loop, smooth in the gains: :func:`operating_points` then
    :func:`growth_rates`, averaged. Vmap it over a batch like :func:`ehss_jax.simulate.simulate`.
    """
    X, k = operating_points(controller, gains, params, scenario, model, config, n_points)
    return jnp.mean(growth_rates(controller, gains, params, scenario, model, config, X, k))

