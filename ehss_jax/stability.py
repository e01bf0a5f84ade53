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
as the zero ones of a sample map do). A state that the sample leaves exactly as it is (a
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


@_log_radius.defjvp
def _log_radius_jvp(primals, tangents):
    # d|lambda| of the dominant eigenvalue from its right and left eigenvectors,
    # d lambda = w^T dJ v / w^T v: the first-order perturbation of a simple eigenvalue.
    # (A complex pair's two members have the same modulus and the same derivative of it.)
    # Written in real arithmetic so that it stays linear in dJ and transposes (reverse mode).
    (J,), (dJ,) = primals, tangents
    # one LAPACK call for both sets of eigenvectors, paired by index (half the price of a second
    # decomposition of J^T, whose eigenvalues had to be matched to J's by distance). LAPACK's left
    # eigenvector u has u^H J = lambda u^H, so w = conj(u) is J^T's right one.
    lam, U, V = jax.lax.linalg.eig(J, compute_left_eigenvectors=True, compute_right_eigenvectors=True)
    i = jnp.argmax(jnp.abs(lam))
    lm, v, w = lam[i], V[:, i], jnp.conj(U[:, i])
    den = w @ v
    a = jnp.abs(lm)
    tiny = jnp.finfo(J.dtype).tiny
    # a defective or repeated dominant eigenvalue has no derivative (w^T v = 0); it contributes none
    ok = jnp.isfinite(den) & (jnp.abs(den) > 1e-10)
    q = jnp.where(ok, jnp.conj(lm) / jnp.where(ok, den, 1.0), 0.0) / (a * a + tiny)
    vr, wr = jnp.real(v).astype(J.dtype), jnp.real(w).astype(J.dtype)
    vi, wi = jnp.imag(v).astype(J.dtype), jnp.imag(w).astype(J.dtype)
    dvr, dvi = dJ @ vr, dJ @ vi
    pr = wr @ dvr - wi @ dvi
    pi = wr @ dvi + wi @ dvr
    d = jnp.real(q).astype(J.dtype) * pr - jnp.imag(q).astype(J.dtype) * pi
    return jnp.log(a + tiny).astype(J.dtype), d


def log_spectral_radius(J):
    """log of J's spectral radius, its derivative that of the dominant eigenvalue (module docstring).

    Rows that are exactly unit vectors (states the sample leaves unchanged) are removed
    first. The derivative is zero where the dominant eigenvalue is defective (no derivative
    exists there).
    """
    n = J.shape[0]
    frozen = jnp.all(J == jnp.eye(n, dtype=J.dtype), axis=1)
    J = jnp.where(frozen[:, None] | frozen[None, :], 0.0, J)
    # a loop's states differ by decades in scale (m, Pa, V): a diagonal similarity (not
    # differentiated; it keeps the eigenvalues) conditions the eigenvectors
    d = jax.lax.stop_gradient(_balance(J))
    return _log_radius(J * (d[None, :] / d[:, None]))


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


def growth_rates(controller: str, gains, params: Params, scenario: Scenario, model: Model | None,
                 config: SimConfig, X, k):
    """Growth rate [1/s] of the frozen linearised loop at each operating point (X, k).

    Differentiable with respect to ``gains`` (the operating points are held).
    """
    dtype = dtype_of(config)
    model = Model() if model is None else model
    gains, params, scenario, model = cast((gains, params, scenario, model), dtype)
    ctrl = CONTROLLERS[controller]
    X0 = (jnp.zeros(6, dtype), ctrl.init(gains, model, dtype), jnp.zeros((), dtype), jnp.zeros((), dtype),
          jnp.zeros((), dtype))
    _, unravel = ravel_pytree(X0)
    f = _loop(controller, gains, params, scenario, model, config)
    T = 1.0 / config.rate

    def one(Xf, kk):
        t = kk.astype(dtype) * T
        J = jax.jacfwd(lambda v: ravel_pytree(f(unravel(v), t))[0])(Xf)
        return log_spectral_radius(J) * config.rate

    return jax.vmap(one)(X, k)


def loop_growth(controller: str, gains, params: Params, scenario: Scenario, model: Model | None = None,
                config: SimConfig = SimConfig(), n_points: int = 50):
    """The mean frozen growth rate [1/s] over ``n_points`` along the reference: < 0 is stable.

    One number per closed loop, smooth in the gains: :func:`operating_points` then
    :func:`growth_rates`, averaged. Vmap it over a batch like :func:`ehss_jax.simulate.simulate`.
    """
    X, k = operating_points(controller, gains, params, scenario, model, config, n_points)
    return jnp.mean(growth_rates(controller, gains, params, scenario, model, config, X, k))

