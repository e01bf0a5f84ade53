"""Parameter identification from a rig's log: multiple shooting, Levenberg-Marquardt, Fisher errors.

The problem. A log gives the applied valve command ``u`` and the measured position ``y``
(optionally the chamber pressures ``P1``, ``P2``) at a fixed rate. The truth plant of
MODEL.md section 1, driven open loop by ``u`` (held over each sample, as on the rig), should
reproduce them. Replaying ``u`` from one initial state over the whole log is a poor
formulation: position integrates flow, so a small error in any parameter drifts the
replay away, and the sensitivities of a 10 s replay of a lightly damped, sticking piston
are neither small nor smooth.

The formulation (multiple shooting). The log is cut into windows of ``window_s``; every
window starts from its own state ``s_j = (y, v, P1, P2, sigma0 z, xv)``, an unknown
beside the parameters. Residuals are

* data: the window's simulated position (and pressures) minus the measured ones, divided
  by the measurement noise (re-estimated from the residuals, per channel);
* continuity: the state at a window's end minus the next window's start, divided by a
  tight tolerance, so at the solution the windows join into one trajectory;
* a very weak pull of every window state towards its guess from the data, which only
  decides directions the data leave free (e.g. the bristle state of very stiff bristles);
  it does not bias anything the data determine.

Each window is short, so its sensitivities stay bounded, and the states absorb the drift
while the parameters are still wrong. The Jacobian is exact (forward mode through the
engine's own substep, :func:`ehss_jax.model.plant.advance`), per window with respect to
(parameters, that window's state); the Gauss-Newton normal matrix is assembled from those
blocks and solved dense (about 1,200 unknowns for 10 s at 1 kHz with 50 ms windows).

Positive parameters are fitted as logarithms, so a step is a relative change and no
iterate leaves the positive range; with Fc and Fs both fitted, Fs's coordinate is
log(Fs/Fc) >= 0. The step is Levenberg-Marquardt (Marquardt's scaling by the diagonal,
Nielsen's damping update) with box bounds held by an active set.

Getting there from afar: the continuity tolerance is tightened in stages (1e-1 to 1e-4 of
the state scales, then 1e-5 for the final fit; the window states alone move first), so each window first fits its own
data; an equation-error regression on the measured pressures gives the first m, B, Fc,
beta and Ct (:func:`regression_start`); and a few loose-continuity iterations from each
decade of sigma0 and of vs pick those two (``SCREEN``), which a local step misses from afar.

Confidence. At the solution, the parameters' covariance is the parameter block of the
inverse Gauss-Newton information (the states profiled out), with the noise levels
estimated from the residuals. Standard errors are reported for log-parameters (relative
errors) and in the parameters' units. A parameter whose standard error exceeds
``max_rel_se``, or that ends on a bound, is reported as not identified and gets no value in
the ``set`` of ``identified.json``; near-singular directions are listed with the parameters
that load on them. A fit that does not explain the log (not converged, or a position
residual that is not white while the piston moves) reports nothing as identified.

Assumptions, stated: the model structure is right (the truth plant of MODEL.md with the
parameters not identified at their given values); measurement errors are independent
between samples (quantisation of a moving piston is close to that; a piston standing
still for long makes its quantisation error correlated, and the standard errors then
optimistic); ``u`` is the command the valve received.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model import plant as plant_mod
from ..model.params import FIELDS, ParamError, Setup, cast, check_setup, flatten, replace_path
from ..model.sensors import quantise

# The default set: what a log like the shipped sample (a chirp, steps and a dither, in
# closed loop, with pressures) determines over most of the Monte Carlo box. Where one is
# not determined (a tiny leakage, bristles too stiff for the position resolution), the fit
# says so instead of reporting a number.
DEFAULT_PARAMS = ("plant.beta", "plant.m", "plant.Ct", "plant.B", "friction.Fc", "friction.Fs",
                  "friction.vs", "friction.sigma0")
# Fields a log can inform: the dynamics' coefficients. Geometry the engineer measures with a
# ruler, the stroke, saturation and the initial position are not identified.
IDENTIFIABLE = ("plant.m", "plant.beta", "plant.Ct", "plant.B", "plant.kq", "plant.tau_v", "plant.Ps",
                "plant.V01", "plant.V02", "plant.A1", "plant.A2",
                "friction.sigma0", "friction.sigma1", "friction.sigma2", "friction.Fc", "friction.Fs",
                "friction.vs", "friction.lam")

# characteristic sizes of the window states (y, v, P1, P2, sigma0 z, xv): the unknowns are
# the states divided by these, so that one unit means about the same to every component
STATE_SCALE = np.array([1e-3, 1e-2, 1e5, 1e5, 10.0, 0.1])
CONTINUITY = 1e-5   # continuity tolerance, in units of STATE_SCALE
STATE_PRIOR = 1e-4
# starts tried for the coefficients a local step does not find from afar (see identify)
SCREEN = (("friction.sigma0", (1e4, 1e5, 1e6, 1e7, 1e8)), ("friction.vs", (1e-3, 3e-3, 1e-2, 3e-2)))
SCREEN_ITER = 10
# the continuation: (continuity tolerance, parameters free), states alone first
KAPPA_STAGES = ((1e-1, False), (1e-1, True), (1e-2, True), (1e-3, True), (1e-4, True))
NULL_INFORMATION = 1e-6  # information below this (a standard error above 1e3 in log units) is none
MAX_RESIDUAL_CORRELATION = 0.5  # lag-1 autocorrelation of the moving piston's position residual  # weight of the pull towards the guessed states, per unit of STATE_SCALE


class Excitation(NamedTuple):
    """The synthetic experiment of :func:`synth_log`: a closed-loop P controller on a reference.

    The reference has three parts, in this order:

    1. a logarithmic chirp (``chirp_share`` of the log), for the hydraulic resonance;
    2. a velocity staircase (``ramp_share``): ramps at each speed of ``ramp_speeds``, out and
       back, ``ramp_hold`` each; steady sliding at known speeds maps the
       Stribeck curve, which the steps and the chirp see only in passing;
    3. a staircase of positions (the rest), with rests where the piston sticks and breaks away.

    A pseudo-random binary dither on the command excites the hydraulics during the chirp and
    the steps; it is off on the velocity staircase (0.3 V of dither alone moves the piston at
    about 30 mm/s, which would turn steady sliding into presliding back and forth).

    Attributes:
        chirp_amp: chirp amplitude [m].
        chirp_f0, chirp_f1: chirp start and end frequency [Hz].
        chirp_share, ramp_share: shares of the log's length [-].
        ramp_speeds: speeds of the velocity staircase [m/s].
        ramp_hold: time at each speed [s].
        steps: positions of the staircase [m], visited in turn.
        step_hold: time on each step [s].
        kp: proportional gain of the rig's controller [V/m].
        dither: dither amplitude [V].
        dither_hold: dither switching period [s].
    """

    chirp_amp: float = 0.02
    chirp_f0: float = 0.2
    chirp_f1: float = 6.0
    chirp_share: float = 0.4
    ramp_share: float = 0.3
    ramp_speeds: tuple = (0.001, 0.002, 0.004, 0.008, 0.016, 0.032)
    ramp_hold: float = 0.25
    steps: tuple = (0.02, -0.01, 0.035, -0.03, 0.005, -0.04, 0.025, 0.0)
    step_hold: float = 0.6
    kp: float = 200.0
    dither: float = 0.3
    dither_hold: float = 0.02


def excitation_reference(t, exc: Excitation, duration: float):
    """The reference position r(t) [m] of :class:`Excitation` (numpy, t an array)."""
    t = np.asarray(t, dtype=float)
    t1 = exc.chirp_share * duration
    t2 = t1 + exc.ramp_share * duration
    k = math.log(exc.chirp_f1 / exc.chirp_f0) / t1
    phase = 2.0 * math.pi * exc.chirp_f0 * np.expm1(k * np.clip(t, 0.0, t1)) / k
    r = exc.chirp_amp * np.sin(phase)  # ends at the chirp's last value
    # velocity staircase: each speed out and back (so the piston does not drift), then the next
    n_seg = max(1, int(math.ceil((t2 - t1) / exc.ramp_hold)))
    speeds = np.array([exc.ramp_speeds[(i // 2) % len(exc.ramp_speeds)] * (-1.0) ** i for i in range(n_seg)])
    edges = t1 + exc.ramp_hold * np.arange(n_seg + 1)
    start = exc.chirp_amp * math.sin(2.0 * math.pi * exc.chirp_f0 * math.expm1(k * t1) / k)
    pos_at_edges = start + np.concatenate([[0.0], np.cumsum(speeds * exc.ramp_hold)])
    seg = np.clip(((t - t1) // exc.ramp_hold).astype(int), 0, n_seg - 1)
    ramp = pos_at_edges[seg] + speeds[seg] * (t - edges[seg])
    r = np.where((t > t1) & (t <= t2), ramp, r)
    idx = np.floor(np.maximum(t - t2, 0.0) / exc.step_hold).astype(int) % len(exc.steps)
    return np.where(t > t2, np.asarray(exc.steps, dtype=float)[idx], r)


def synth_log(setup: Setup, *, duration: float = 10.0, rate: float = 1000.0, substeps: int = 10, seed: int = 0,
              excitation: Excitation = Excitation()) -> dict:
    """A rig's log generated from the truth ``setup`` (float64): columns t, u, y, P1, P2.

    The truth plant (the engine's substep, ``substeps`` per sample) runs under the closed-loop
    P controller of ``excitation``; the position is measured with ``setup.sensors``'s noise and
    quantiser, the pressures with its pressure noise. ``u[k]`` is the command applied over
    [t_k, t_k+1) (the controller's output from the sample at t_k, saturated), so the log is
    what an identification run must explain.
    """
    if not jax.config.read("jax_enable_x64"):
        raise RuntimeError("synth_log needs float64: call ehss_jax.enable_x64() at start-up")
    check_setup(setup)
    n = int(round(duration * rate))
    T = 1.0 / rate
    t = np.arange(n) * T
    r = excitation_reference(t, excitation, duration)
    rng = np.random.default_rng(seed)
    n_hold = max(1, int(round(excitation.dither_hold * rate)))
    dither = excitation.dither * np.repeat(rng.choice([-1.0, 1.0], size=-(-n // n_hold)), n_hold)[:n]
    t1 = excitation.chirp_share * duration
    dither[(t > t1) & (t <= t1 + excitation.ramp_share * duration)] = 0.0
    noise = jax.random.normal(jax.random.PRNGKey(seed), (n, 3), dtype=jnp.float64)
    prm = setup.params
    s = prm.sensors
    c = plant_mod.coefficients(prm, prm.plant.m, jnp.float64(T / substeps))
    umax = prm.plant.umax

    def body(x, inp):
        tk, rk, dk, nk = inp
        ym = quantise(x[0] + s.pos_noise * nk[0], s.pos_quant)
        u = jnp.clip(excitation.kp * (rk - ym) + dk, -umax, umax)
        meas = jnp.stack([ym, u, x[2] + s.p_noise * nk[1], x[3] + s.p_noise * nk[2]])
        return plant_mod.advance(x, u, tk, 0.0, c, substeps), meas

    x0 = plant_mod.initial_state(prm, jnp.float64)
    _, out = jax.lax.scan(jax.jit(body), x0, (jnp.asarray(t), jnp.asarray(r), jnp.asarray(dither), noise))
    out = np.asarray(out)
    return {"t": t, "u": out[:, 1], "y": out[:, 0], "P1": out[:, 2], "P2": out[:, 3]}


# --- the fit ---------------------------------------------------------------


class Fit(NamedTuple):
    """What :func:`identify` found (numpy values; see :func:`result_dict` for the file form)."""

    names: tuple
    given: np.ndarray         # the values given (nominal or --set): the guesses
    initial: np.ndarray       # starting values (after the regression start)
    value: np.ndarray         # fitted values
    log_se: np.ndarray        # standard errors of log(value)
    se: np.ndarray            # standard errors in the parameters' units (delta method)
    correlation: np.ndarray   # (p, p)
    identified: np.ndarray    # bool (p,)
    at_bound: np.ndarray      # bool (p,): ended on its range's bound, or Fs on Fc
    adequate: bool            # converged, with a white position residual where the piston moves
    whiteness: float          # lag-1 autocorrelation of that residual
    weak: list                # [(se_log, {name: loading})] near-singular directions
    sigma_y: float            # estimated position noise [m]
    sigma_p: float | None     # estimated pressure noise [Pa]
    rmse_y: float             # position residual RMS [m]
    rmse_p: float | None
    iterations: int
    converged: bool
    cost: float
    continuity_max: float     # largest continuity defect at the solution, in units of STATE_SCALE
    window: int               # samples per window
    n_windows: int
    substeps: int
    y_sim: np.ndarray         # simulated position over the used samples
    p_sim: np.ndarray | None  # (n, 2)
    t: np.ndarray
    y: np.ndarray
    P: np.ndarray | None
    u: np.ndarray
    history: list             # [(iteration, cost, lambda)]


def check_params(names, setup: Setup) -> tuple:
    """Validate ``--params`` paths; returns them as a tuple. Raises ParamError naming the bad one."""
    from ..model.params import suggest

    names = tuple(n.strip() for n in names if n.strip())
    if not names:
        raise ParamError(f"--params is empty: give GROUP.FIELD paths, e.g. {','.join(DEFAULT_PARAMS[:3])}")
    flat = flatten(setup)
    for n in names:
        if n not in IDENTIFIABLE:
            raise ParamError(f"--params: '{n}' cannot be identified{suggest(n, IDENTIFIABLE)}; "
                             f"allowed: {', '.join(IDENTIFIABLE)}")
        v = float(flat[n])
        if not v > 0:
            raise ParamError(f"--params: {n} = {v:g} cannot start a log-space fit: "
                             f"give a positive first guess with --set {n}=VALUE")
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ParamError(f"--params names {dup} twice")
    return names


def _setup_with(setup: Setup, names, values) -> Setup:
    for n, v in zip(names, values):
        setup = replace_path(setup, n, v)
    return setup


def identify(log, setup: Setup, names=DEFAULT_PARAMS, *, window_s: float = 0.05, substeps: int = 4,
             max_iter: int = 60, max_rel_se: float = 0.1, screen: bool = True, log_fn=None) -> Fit:
    """Fit ``names`` (``--set`` paths) of ``setup`` to ``log`` (a :class:`~.rig_log.RigLog`-like object
    with t, u, y, rate and optional P1, P2). Every other field keeps its value in ``setup``.

    Args:
        window_s: shooting window [s]; shorter windows make each window's sensitivities
            smaller and the problem larger.
        substeps: plant substeps per log sample.
        max_iter: Levenberg-Marquardt iterations per noise level (the fit runs twice: with
            a first guess of the noise, then with the noise its residuals show).
        max_rel_se: a parameter whose standard error (of its log, i.e. relative) exceeds this
            is not identified; directions of the information beyond it are returned as
            near-singular, with the parameters that load on them.
        screen: try several starts for sigma0 and vs (see SCREEN) before the continuation.

    Returns:
        :class:`Fit`. ``adequate`` False (not converged, or a position residual that is not
        white where the piston moves) means no parameter is reported as identified.
    """
    if not jax.config.read("jax_enable_x64"):
        raise RuntimeError("identification runs in float64: call ehss_jax.enable_x64() at start-up")
    names = check_params(names, setup)
    say = log_fn or (lambda s: None)
    p = len(names)
    T = 1.0 / float(log.rate)
    W = max(2, int(round(window_s * log.rate)))
    N = len(log.t) // W
    if N < 2:
        raise ParamError(f"the log holds {len(log.t)} samples: too few for two windows of {W} (window_s = {window_s:g} s)")
    n = N * W
    t = np.asarray(log.t[:n], float) - float(log.t[0])
    u = np.asarray(log.u[:n], float)
    y = np.asarray(log.y[:n], float)
    has_p = log.P1 is not None
    P = np.stack([log.P1[:n], log.P2[:n]], axis=1).astype(float) if has_p else None
    given = np.array([float(flatten(setup)[k]) for k in names])
    setup = regression_start(setup, names, t, u, y, P, float(log.rate))
    flat = flatten(setup)
    theta0 = np.log(np.array([float(flat[k]) for k in names]))
    # the fit stays within 5 decades of its start (and the fields' ranges): a parameter
    # the data do not pin must not run off to 1e-30 and take the conditioning with it
    lo = np.maximum([_log_bound(k, 0) for k in names], theta0 - math.log(1e5))
    hi = np.minimum([_log_bound(k, 1) for k in names], theta0 + math.log(1e5))

    u_w = jnp.asarray(u.reshape(N, W))
    y_w = jnp.asarray(y.reshape(N, W))
    P_w = jnp.asarray(P.reshape(N, W, 2)) if has_p else jnp.zeros((N, W, 2))
    t0s = jnp.asarray(t[::W][:N])
    base = cast(setup, jnp.float64)
    # Fs >= Fc (the breakaway force is at least the Coulomb force; below it the Stribeck curve
    # would dip, a degenerate corner where vs loses its meaning). With both fitted, Fs's
    # coordinate is log(Fs / Fc) >= 0, a plain bound; with Fs alone, log Fs >= log Fc.
    ratio = None
    if "friction.Fs" in names:
        i_fs = names.index("friction.Fs")
        if "friction.Fc" in names:
            ratio = (i_fs, names.index("friction.Fc"))
            theta0[i_fs] = max(theta0[i_fs] - theta0[ratio[1]], 0.0)
            lo[i_fs], hi[i_fs] = 0.0, math.log(100.0)
        else:
            lo[i_fs] = max(lo[i_fs], math.log(float(setup.friction.Fc)))
    theta0 = np.clip(theta0, lo, hi)
    # log-values = A theta (A is the identity but for the ratio's row)
    A = np.eye(p)
    if ratio is not None:
        A[ratio[0], ratio[1]] = 1.0
    static = dict(names=names, substeps=int(substeps), has_p=has_p, ratio=ratio)
    data = (u_w, t0s, y_w, P_w, jnp.float64(T))

    def residuals(theta, S, wy, wp):
        return _residuals(jnp.asarray(theta), jnp.asarray(S), base, *data, jnp.float64(wy), jnp.float64(wp), **static)

    def blocks(theta, S, wy, wp):
        return _blocks(jnp.asarray(theta), jnp.asarray(S), base, *data, jnp.float64(wy), jnp.float64(wp), **static)

    def window_run(theta, S):
        return _runs(jnp.asarray(theta), jnp.asarray(S), base, u_w, t0s, jnp.float64(T), names=names,
                     substeps=int(substeps), ratio=ratio)

    S_guess = _guess_states(t, u, y, P, W, N, setup, T)
    S = S_guess.copy()
    theta = theta0.copy()
    sigma_y, sigma_p = 1e-6, 1e4
    history = []
    it_total = 0
    converged = False
    # Two coefficients a local step does not find from afar: the bristle stiffness (a
    # soft-bristle model fits a stiff log by other means) and the Stribeck velocity (from a
    # vs ten times too large the fit flattens the hump, Fs -> Fc, where vs has no effect).
    # For each in turn, a few loose-continuity iterations from every candidate, and the
    # lowest cost goes on.
    for name, grid in SCREEN:
        if name not in names or not screen:
            continue
        i0 = names.index(name)
        cands = [float(np.exp(theta[i0]))]  # (sigma0 and vs are never the ratio coordinate)
        cands += [c for c in grid if all(abs(math.log(c / d)) > 0.5 for d in cands)]
        best = None
        for cand in sorted(cands):
            th = theta.copy()
            th[i0] = math.log(cand)
            th, Sc, it, _, cost = _levenberg_marquardt(
                th, S.copy(), S_guess, lo, hi, residuals, blocks, 1.0 / sigma_y, 1.0 / sigma_p, N, p,
                SCREEN_ITER, history, it_total, say, kappa=1e-1, free_theta=True, tol=1e-6)
            it_total += it
            say(f"{name} start {cand:.3g}: cost {cost:.6g} -> {math.exp(th[i0]):.3g}")
            if best is None or cost < best[0]:
                best = (cost, th, Sc)
        _, theta, S = best

    # Continuation in the continuity tolerance: with loose continuity every window fits its
    # own data from its own start (robust to a poor first guess); tightening it joins them.
    # The states move first, alone, so that poor guessed states do not drag the parameters.
    wy, wp = 1.0 / sigma_y, 1.0 / sigma_p
    for kappa, free in KAPPA_STAGES:
        theta, S, it, converged, cost = _levenberg_marquardt(
            theta, S, S_guess, lo, hi, residuals, blocks, wy, wp, N, p, max_iter, history, it_total, say,
            kappa=kappa, free_theta=free, tol=1e-6)
        it_total += it
        say(f"continuity {kappa:g}{'' if free else ' (states only)'}: {it} iterations, cost {cost:.6g}")
    for stage in range(2):
        wy, wp = 1.0 / sigma_y, 1.0 / sigma_p
        theta, S, it, converged, cost = _levenberg_marquardt(
            theta, S, S_guess, lo, hi, residuals, blocks, wy, wp, N, p, max_iter, history, it_total, say)
        it_total += it
        r, _ = residuals(jnp.asarray(theta), jnp.asarray(S), 1.0, 1.0)
        r = np.asarray(r)
        ry = r[:, :W].reshape(-1)
        sigma_y = max(float(np.sqrt(np.mean(ry ** 2))), 1e-9)
        if has_p:
            sigma_p = max(float(np.sqrt(np.mean(r[:, W:] ** 2))), 1e-3)
        say(f"stage {stage + 1}: {it} iterations, position noise {sigma_y * 1e6:.3g} um"
            + (f", pressure noise {sigma_p:.3g} Pa" if has_p else ""))

    wy, wp = 1.0 / sigma_y, 1.0 / sigma_p
    H, g, cost, cont = _normal_equations(theta, S, S_guess, blocks, wy, wp, N, p)
    cov_i, null_i = _parameter_covariance(H, p)
    cov = A @ cov_i @ A.T  # of the log-values
    log_se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    d = np.where(log_se > 0, log_se, 1.0)
    corr = cov / np.outer(d, d)
    identified, weak = _identifiability(cov, names, max_rel_se)
    # directions the data do not inform at all (e.g. B against sigma2, which act only as their
    # sum): their parameters have no finite standard error; the others' come from the
    # pseudo-inverse, which is what they are when those directions are free
    for k in range(null_i.shape[1]):
        v = A @ null_i[:, k]
        v = v / np.linalg.norm(v)
        # any part of an uninformed direction is infinite variance (B = 5000 beside sigma2 = 70
        # loads only 0.014 on their null direction in logs, yet B can be anything in [0, B + sigma2])
        named = {names[i]: float(v[i]) for i in np.argsort(-np.abs(v)) if abs(v[i]) > 1e-6}
        weak.insert(0, (math.inf, named))
        for i in range(p):
            if abs(v[i]) > 1e-6:
                log_se[i] = math.inf
                corr[i, :] = corr[:, i] = math.nan
                identified[i] = False
    # A parameter that ends on a bound (its range, or Fs = Fc) is not at an interior minimum:
    # the Gauss-Newton standard error does not describe it, so it is not reported as identified.
    at_bound = (theta <= lo + 1e-6) | (theta >= hi - 1e-6)
    identified &= ~at_bound
    value = np.exp(A @ theta)
    ys, ps, _ = window_run(theta, S)
    y_sim = np.asarray(ys).reshape(-1)
    p_sim = np.asarray(ps).reshape(-1, 2) if has_p else None
    # Is the model explaining the log? Then the position residual is the sensor's noise: white
    # while the piston moves (quantisation of a resting piston is constant, so rests are left
    # out). A misfit leaves a smooth, strongly correlated residual. Without an adequate fit no
    # standard error means anything, and nothing is reported as identified.
    whiteness = residual_correlation(y - y_sim, y_sim, float(log.rate))
    adequate = bool(converged and whiteness < MAX_RESIDUAL_CORRELATION)
    if not adequate:
        identified[:] = False
    return Fit(names=names, given=given, initial=np.exp(A @ theta0), value=value, log_se=log_se, se=value * log_se,
               correlation=corr, identified=identified, at_bound=at_bound, adequate=adequate,
               whiteness=whiteness, weak=weak, sigma_y=sigma_y,
               sigma_p=sigma_p if has_p else None, rmse_y=float(np.sqrt(np.mean((y_sim - y) ** 2))),
               rmse_p=float(np.sqrt(np.mean((p_sim - P) ** 2))) if has_p else None, iterations=it_total,
               converged=converged, cost=cost, continuity_max=cont, window=W, n_windows=N, substeps=substeps,
               y_sim=y_sim, p_sim=p_sim, t=t + float(log.t[0]), y=y, P=P, u=u, history=history)


def _values(theta, names, ratio):
    """The parameters' values from the internal coordinates: logs, except that with ``ratio``
    = (i_Fs, i_Fc) coordinate i_Fs is log(Fs / Fc), so that Fs >= Fc is a plain bound (>= 0)."""
    vals = [jnp.exp(theta[i]) for i in range(len(names))]
    if ratio is not None:
        vals[ratio[0]] = vals[ratio[0]] * vals[ratio[1]]
    return vals


def _window_run(theta, S, setup, u_w, t0, T, names, substeps, ratio=None):
    """One window from scaled start state S: positions and pressures at its W samples, and its
    scaled end state. ``setup`` holds every other field; ``theta`` the internal coordinates."""
    st = _setup_with(setup, names, _values(theta, names, ratio))
    prm = st.params
    c = plant_mod.coefficients(prm, prm.plant.m, T / substeps)
    scale = jnp.asarray(STATE_SCALE)
    x = (S * scale).at[4].divide(prm.friction.sigma0)

    def body(x, inp):
        uk, k = inp
        return plant_mod.advance(x, uk, t0 + k * T, 0.0, c, substeps), x

    x_end, xs = jax.lax.scan(body, x, (u_w, jnp.arange(u_w.shape[0], dtype=u_w.dtype)))
    s_end = x_end.at[4].multiply(prm.friction.sigma0) / scale
    return xs[:, 0], xs[:, 2:4], s_end


def _window_res(theta, S, setup, u_w, t0, y_w, P_w, T, wy, wp, names, substeps, has_p, ratio):
    ys, ps, s_end = _window_run(theta, S, setup, u_w, t0, T, names, substeps, ratio)
    r = (ys - y_w) * wy
    if has_p:
        r = jnp.concatenate([r, ((ps - P_w) * wp).reshape(-1)])
    return r, s_end


_STATIC = ("names", "substeps", "has_p", "ratio")


@functools.partial(jax.jit, static_argnames=("names", "substeps", "ratio"))
def _runs(theta, S, setup, u_w, t0s, T, *, names, substeps, ratio=None):
    def one(S_j, u_j, t0):
        return _window_run(theta, S_j, setup, u_j, t0, T, names, substeps, ratio)
    return jax.vmap(one)(S, u_w, t0s)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _residuals(theta, S, setup, u_w, t0s, y_w, P_w, T, wy, wp, *, names, substeps, has_p, ratio=None):
    def one(S_j, u_j, t0, yj, Pj):
        return _window_res(theta, S_j, setup, u_j, t0, yj, Pj, T, wy, wp, names, substeps, has_p, ratio)
    return jax.vmap(one)(S, u_w, t0s, y_w, P_w)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _blocks(theta, S, setup, u_w, t0s, y_w, P_w, T, wy, wp, *, names, substeps, has_p, ratio=None):
    """Per window: residuals, scaled end state, and their Jacobians in (theta, S_j)."""
    def one(S_j, u_j, t0, yj, Pj):
        def f(th, s):
            return _window_res(th, s, setup, u_j, t0, yj, Pj, T, wy, wp, names, substeps, has_p, ratio)
        (r, s_end), (Jr, Js) = _value_and_jacfwd(f, theta, S_j)
        return r, s_end, Jr, Js
    return jax.vmap(one)(S, u_w, t0s, y_w, P_w)


def residual_correlation(res, y_sim, rate, v_min=2e-3):
    """Lag-1 autocorrelation of the position residual over the samples where the model moves
    faster than ``v_min`` [m/s] (and so does the quantiser's error)."""
    v = np.gradient(y_sim) * rate
    keep = np.abs(v[:-1]) > v_min
    a, b = res[:-1][keep], res[1:][keep]
    if a.size < 50:
        return math.nan
    a, b = a - a.mean(), b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / den if den > 0 else 0.0


def _value_and_jacfwd(f, theta, S):
    """(f(theta, S), (d/dtheta, d/dS)) of a pair-valued f, by forward mode (one pass per input direction)."""
    p, k = theta.shape[0], S.shape[0]
    basis = jnp.eye(p + k, dtype=theta.dtype)

    def jvp(v):
        return jax.jvp(f, (theta, S), (v[:p], v[p:]))

    prim, tang = jax.vmap(jvp, out_axes=(None, 0))(basis)
    r_t, s_t = tang  # (p + k, m), (p + k, 6)
    return prim, (r_t.T, s_t.T)  # Jacobians (m, p + k), (6, p + k)


def _log_bound(name, side):
    group, _, field = name.rpartition(".")
    spec = FIELDS[group][field]
    v = spec.hi if side else spec.lo
    if side == 0:
        return -np.inf if v <= 0 else math.log(v)
    return np.inf if not math.isfinite(v) else math.log(v)


def regression_start(setup: Setup, names, t, u, y, P, rate):
    """First guesses of the mechanical and hydraulic coefficients from the measured pressures,
    by linear least squares on the equations of MODEL.md section 1 with derivatives of the
    smoothed signals (an equation-error fit: no simulation, so no drift and no local minima).

    * force balance A1 P1 - A2 P2 = m a + (B + sigma2) v + sign(v) Fc on the samples in steady
      sliding (|v| above 5 vs and 20 mm/s, past the Stribeck hump) gives m, B and Fc (Fs keeps
      its ratio to Fc);
    * chamber continuity V1 dP1 = beta (kq xv R1 - A1 v - Ct dP) (and chamber 2), with the spool
      xv the command through the valve's first-order lag, gives beta and beta Ct.

    Only fields in ``names`` change, and only to a positive estimate within a factor 1e3 of
    the given value (a regression on a log that does not excite a term keeps the guess).
    Returns ``setup`` unchanged without pressures.
    """
    if P is None:
        return setup
    from scipy.signal import lfilter, savgol_filter

    T = 1.0 / rate
    win = max(7, int(round(0.021 * rate)) | 1)
    v = savgol_filter(y, win, 3, deriv=1, delta=T)
    a = savgol_filter(y, win, 3, deriv=2, delta=T)
    P1 = savgol_filter(P[:, 0], win, 3)
    P2 = savgol_filter(P[:, 1], win, 3)
    dP1 = savgol_filter(P[:, 0], win, 3, deriv=1, delta=T)
    dP2 = savgol_filter(P[:, 1], win, 3, deriv=1, delta=T)
    pl, fr = setup.plant, setup.friction
    A1, A2, Ps, Pr = (float(x) for x in (pl.A1, pl.A2, pl.Ps, pl.Pr))
    est = {}
    # fast sliding only (|v| above 5 vs, and 20 mm/s): past the Stribeck hump, where the friction
    # is its Coulomb level (a Stribeck regressor would trade off against the Coulomb one; the
    # hump is left to the fit, with Fs at the given ratio to Fc). Soft bristles (Fs/sigma0 not
    # small against the travel) never reach their steady state; there this is only a start.
    slide = np.abs(v) > max(0.02, 5.0 * float(fr.vs))
    if slide.sum() > 50:
        X = np.stack([a[slide], v[slide], np.sign(v[slide])], axis=1)
        F = A1 * P1[slide] - A2 * P2[slide]
        (m, Bsum, Fc), *_ = np.linalg.lstsq(X, F, rcond=None)
        ratio = float(fr.Fs) / max(float(fr.Fc), 1e-12)
        est.update({"plant.m": m, "plant.B": Bsum - float(fr.sigma2), "friction.Fc": Fc, "friction.Fs": Fc * ratio})
    tau = float(pl.tau_v)
    xv = u if tau <= 0 else lfilter([1.0 - math.exp(-T / tau)], [1.0, -math.exp(-T / tau)], np.r_[u[0], u[:-1]])
    V1 = float(pl.V01) + A1 * y
    V2 = float(pl.V02) - A2 * y
    pos = xv >= 0
    R1 = np.sqrt(np.maximum(np.where(pos, Ps - P1, P1 - Pr), 0.0))
    R2 = np.sqrt(np.maximum(np.where(pos, P2 - Pr, Ps - P2), 0.0))
    kq = float(pl.kq)
    dP = P1 - P2
    X = np.concatenate([np.stack([kq * xv * R1 - A1 * v, -dP], 1), np.stack([-kq * xv * R2 + A2 * v, dP], 1)])
    Y = np.concatenate([V1 * dP1, V2 * dP2])
    (beta, bCt), *_ = np.linalg.lstsq(X, Y, rcond=None)
    est["plant.beta"] = beta
    if beta > 0:
        est["plant.Ct"] = bCt / beta
    flat = flatten(setup)
    for k, val in est.items():
        if k in names and np.isfinite(val) and val > 0:
            old = float(flat[k])
            if 1e-3 < val / old < 1e3:
                setup = replace_path(setup, k, float(val))
    return setup


def _guess_states(t, u, y, P, W, N, setup, T):
    """Window start states from the data: position measured, velocity by a smoothed difference,
    pressures measured (else the symmetric split of the nominal load), bristle force at the
    Coulomb level in the direction of motion, spool at the previous command."""
    pl, fr = setup.plant, setup.friction
    k = np.arange(N) * W
    v_all = np.gradient(np.convolve(y, np.ones(5) / 5.0, mode="same"), T)
    v = v_all[k]
    if P is not None:
        P1 = np.array([P[max(i - 1, 0):i + 2, 0].mean() for i in k])
        P2 = np.array([P[max(i - 1, 0):i + 2, 1].mean() for i in k])
    else:
        a = np.gradient(v_all, T)[k]
        FL = float(pl.m) * a + (float(pl.B) + float(fr.sigma2)) * v + float(fr.Fc) * np.sign(v)
        PL = FL / float(pl.A1)
        Ps = float(pl.Ps)
        P1 = np.clip(0.5 * (Ps + PL), 0.0, Ps)
        P2 = np.clip(0.5 * (Ps - PL), 0.0, Ps)
    Fz = float(fr.Fc) * np.sign(v) * (np.abs(v) > 1e-4)
    xv = u[np.maximum(k - 1, 0)]
    X = np.stack([y[k], v, P1, P2, Fz, xv], axis=1)
    return X / STATE_SCALE


def _normal_equations(theta, S, S_guess, blocks, wy, wp, N, p, kappa=CONTINUITY):
    """Gauss-Newton matrix H, gradient g and cost of the whole problem from the per-window blocks."""
    r, s_end, Jr, Js = (np.asarray(a) for a in blocks(jnp.asarray(theta), jnp.asarray(S), wy, wp))
    # continuity: (s_end_j - S_{j+1}) / CONTINUITY for j < N - 1; its Jacobian is Js / CONTINUITY
    # on (theta, S_j) and -I / CONTINUITY on S_{j+1}
    c = (s_end[:-1] - S[1:]) / kappa
    nvar = p + 6 * N
    H = np.zeros((nvar, nvar))
    g = np.zeros(nvar)
    # data rows: variables (theta, S_j)
    Hd = np.einsum("nmi,nmj->nij", Jr, Jr)
    gd = np.einsum("nmi,nm->ni", Jr, r)
    # continuity rows on (theta, S_j, S_{j+1})
    Jc = np.concatenate([Js[:-1], -np.broadcast_to(np.eye(6), (N - 1, 6, 6)) * 1.0], axis=2) / kappa
    Hc = np.einsum("nmi,nmj->nij", Jc, Jc)
    gc = np.einsum("nmi,nm->ni", Jc, c)
    idx = np.concatenate([np.broadcast_to(np.arange(p), (N, p)), p + 6 * np.arange(N)[:, None] + np.arange(6)], axis=1)
    np.add.at(H, (idx[:, :, None], idx[:, None, :]), Hd)
    np.add.at(g, idx, gd)
    idx2 = np.concatenate([idx[:-1], p + 6 * np.arange(1, N)[:, None] + np.arange(6)], axis=1)
    np.add.at(H, (idx2[:, :, None], idx2[:, None, :]), Hc)
    np.add.at(g, idx2, gc)
    # the weak pull of the states towards their guesses
    dS = (S - S_guess).reshape(-1)
    H[p:, p:] += STATE_PRIOR ** 2 * np.eye(6 * N)
    g[p:] += STATE_PRIOR ** 2 * dS
    cost = 0.5 * (np.sum(r ** 2) + np.sum(c ** 2) + STATE_PRIOR ** 2 * np.sum(dS ** 2))
    return H, g, float(cost), float(np.max(np.abs(c))) * kappa if N > 1 else 0.0


def _cost(theta, S, S_guess, residuals, wy, wp, kappa):
    r, s_end = residuals(jnp.asarray(theta), jnp.asarray(S), wy, wp)
    r, s_end = np.asarray(r), np.asarray(s_end)
    c = (s_end[:-1] - S[1:]) / kappa
    dS = S - S_guess
    val = 0.5 * (np.sum(r ** 2) + np.sum(c ** 2) + STATE_PRIOR ** 2 * np.sum(dS ** 2))
    return float(val) if np.isfinite(val) else math.inf


def _levenberg_marquardt(theta, S, S_guess, lo, hi, residuals, blocks, wy, wp, N, p, max_iter, history, it0, say,
                         kappa=CONTINUITY, free_theta=True, tol=1e-9):
    """Levenberg-Marquardt on (theta, S) with theta in the box [lo, hi]: a coordinate on its bound
    whose step points outwards is held for that step (an active set), so the step of the others
    is the true constrained Gauss-Newton step rather than a clipped one."""
    lam, nu = 1e-3, 2.0

    def normal(theta, S):
        H, g, cost, cont = _normal_equations(theta, S, S_guess, blocks, wy, wp, N, p, kappa)
        if not free_theta:  # the states alone move: the parameters' rows say "no step"
            _hold(H, g, np.arange(p))
        return H, g, cost, cont

    def solve(H, g, lam):
        D = np.maximum(np.diag(H), 1e-12 * max(np.max(np.diag(H)), 1.0))
        A = H + lam * np.diag(D)
        step = -np.linalg.solve(A, g)
        hold = np.zeros(p, bool)
        for _ in range(p):
            out = hold | ((theta <= lo + 1e-12) & (step[:p] < 0)) | ((theta >= hi - 1e-12) & (step[:p] > 0))
            if (out == hold).all():
                break
            hold = out
            A2, g2 = A.copy(), g.copy()
            _hold(A2, g2, np.flatnonzero(hold))
            step = -np.linalg.solve(A2, g2)
        return step

    H, g, cost, _ = normal(theta, S)
    converged = False
    it = 0
    while it < max_iter:
        it += 1
        try:
            step = solve(H, g, lam)
        except np.linalg.LinAlgError:
            lam *= nu
            nu *= 2.0
            continue
        dth = step[:p]
        big = np.max(np.abs(dth)) if p else 0.0
        if big > 1.0:  # at most a factor e per parameter and step: the linearisation is local
            step *= 1.0 / big
        th_new = np.clip(theta + step[:p], lo, hi)
        S_new = S + step[p:].reshape(N, 6)
        new = _cost(th_new, S_new, S_guess, residuals, wy, wp, kappa)
        pred = -(step @ g + 0.5 * step @ (H @ step))
        rho = (cost - new) / pred if pred > 0 else -1.0
        history.append((it0 + it, cost, lam))
        if new < cost and rho > 0:
            rel = (cost - new) / max(cost, 1e-300)
            cost_before = cost
            theta, S = th_new, S_new
            lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            H, g, cost, _ = normal(theta, S)
            say(f"  iteration {it0 + it}: cost {cost:.6g}, lambda {lam:.2g}, step {big:.2g}")
            # the cost is half a chi-square: a decrease below 1e-3 of it changes no estimate by
            # more than a few hundredths of its standard error, so further steps only creep
            if rel < tol or (cost_before - cost) < 1e-3 or (big < 1e-7 and np.max(np.abs(step[p:])) < 1e-7):
                converged = True
                break
        else:
            lam *= nu
            nu *= 2.0
            if lam > 1e12:
                converged = True  # no step of any length lowers the cost: a minimum to the working precision
                break
    return theta, S, it, converged, cost


def _hold(H, g, idx):
    """Make coordinates ``idx`` of the system H step = -g take no step (in place)."""
    H[idx, :] = 0.0
    H[:, idx] = 0.0
    H[idx, idx] = 1.0
    g[idx] = 0.0


def _parameter_covariance(H, p):
    """(covariance, null directions) of the parameters: the pseudo-inverse of their information
    with the states profiled out (Schur complement), and the directions it leaves out."""
    Hss = H[p:, p:]
    Hts = H[:p, p:]
    F = H[:p, :p] - Hts @ np.linalg.solve(Hss, Hts.T)  # the information about the parameters alone
    F = 0.5 * (F + F.T)
    w, V = np.linalg.eigh(F)
    # a direction whose standard error would exceed 1e3 (in log units: a factor e^1000) carries
    # no information; inverting its rounding-level eigenvalue would leak 1e280 into the others
    null = w < NULL_INFORMATION
    return (V[:, ~null] / w[~null]) @ V[:, ~null].T, V[:, null]


def _identifiability(cov, names, max_rel_se):
    """Parameters not identified: those whose own standard error (of the log) is above
    ``max_rel_se``. The near-singular directions (standard error above it) are returned with
    the parameters that load on them (|component| > 0.3): they say which combination the
    data leave free, e.g. two viscous coefficients that only act as their sum."""
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    w, V = np.linalg.eigh(cov)  # variances along the principal directions
    weak = []
    bad = se > max_rel_se
    for k in np.argsort(w)[::-1]:
        s = math.sqrt(max(w[k], 0.0))
        if s <= max_rel_se:
            break
        load = V[:, k]
        named = {names[i]: float(load[i]) for i in np.argsort(-np.abs(load)) if abs(load[i]) > 0.3}
        weak.append((s, named))
    return ~bad, weak


# --- outputs ------------------------------------------------------------------

IDENTIFIED_FILE = "identified.json"
FIT_FILE = "fit.parquet"
BOX_SE = 3.0  # the box written for a sweep or tune spec: the fitted value times exp(+-3 standard errors)
UNIDENTIFIED_SPAN = 10.0  # ... and for a parameter the data do not pin: at most a decade either way


def result_dict(fit: Fit, log, sets=(), max_rel_se: float = 0.1) -> dict:
    """The content of ``identified.json``.

    ``set`` holds ``--set`` assignments that reproduce the identified plant (the given
    ``--set`` values and every identified parameter, for the truth and as ``model.*`` for the
    model-based controllers' design model), so the file is usable as ``--set @identified.json``;
    parameters the data do not identify are left out of it.
    ``box`` gives, per fitted parameter, the range a robust design should cover.
    """
    def num(x):  # JSON has no infinity: an unbounded standard error is null
        return float(x) if np.isfinite(x) else None

    params = {}
    for i, n in enumerate(fit.names):
        ok = bool(fit.identified[i])
        # a parameter the data do not identify gets no value: the fit's number is kept apart
        # ("fitted") for diagnosis, never where a value would be read
        params[n] = {
            "value": float(fit.value[i]) if ok else None, "se": float(fit.se[i]) if ok else None,
            "rel_se": num(fit.log_se[i]), "identified": ok, "at_bound": bool(fit.at_bound[i]),
            "fitted": float(fit.value[i]), "given": float(fit.given[i]), "start": float(fit.initial[i]),
            "unit": FIELDS[n.rpartition(".")[0]][n.rpartition(".")[2]].unit,
        }
    given = {}
    for item in sets:
        k, _, v = item.partition("=")
        if k.strip() not in fit.names:
            given[k.strip()] = float(v)
    # the identified plant, and the same values as the model-based controllers' design model:
    # after identification the controllers are designed on what is known
    # (the given values of plant and friction fields are known to the designer too, unless
    # the --set gave the model its own)
    ident = {n: params[n]["value"] for n in fit.names if params[n]["identified"]}
    known = {k: v for k, v in given.items() if k.split(".")[0] in ("plant", "friction")}
    set_values = {**given, **ident}
    set_values.update({f"model.{k}": v for k, v in {**known, **ident}.items() if f"model.{k}" not in given})
    box = {}
    for n, q in params.items():
        # identified: +-3 standard errors (at most a decade); not: a decade around the given guess
        centre, span = ((q["value"], min(BOX_SE * q["rel_se"], math.log(UNIDENTIFIED_SPAN))) if q["identified"]
                        else (q["given"], math.log(UNIDENTIFIED_SPAN)))
        lo_b, hi_b = math.exp(_log_bound(n, 0)), math.exp(_log_bound(n, 1))
        box[n] = [max(centre * math.exp(-span), lo_b), min(centre * math.exp(span), hi_b)]
    return {
        "kind": "identification",
        "params": params,
        "unidentified": [n for n in fit.names if not params[n]["identified"]],
        "weak_directions": [{"rel_se": num(s), "loadings": d} for s, d in fit.weak],
        "correlation": {"names": list(fit.names),
                        "matrix": [[num(round(float(c), 6)) for c in row] for row in fit.correlation]},
        "set": set_values,
        "box": box,
        "noise": {"y_std_m": fit.sigma_y, "P_std_pa": fit.sigma_p},
        "fit": {"adequate": fit.adequate, "residual_correlation": fit.whiteness,
                "rmse_y_m": fit.rmse_y, "rmse_p_pa": fit.rmse_p, "iterations": fit.iterations,
                "converged": fit.converged, "cost": fit.cost, "continuity_max": fit.continuity_max},
        "data": {"file": str(getattr(log, "source", "")), "sha256": getattr(log, "sha256", ""),
                 "rate_hz": float(log.rate), "samples": int(len(log.t)), "samples_used": int(len(fit.t)),
                 "duration_s": float(len(fit.t) / float(log.rate)), "pressures": fit.P is not None},
        "method": {"window_s": fit.window / float(log.rate), "window_samples": fit.window,
                   "windows": fit.n_windows, "substeps": fit.substeps, "max_rel_se": max_rel_se,
                   "box_se": BOX_SE},
        "sets_given": list(sets),
    }


def fit_frame(fit: Fit):
    """Measured against simulated position (and pressures), per sample, with the residuals."""
    import pandas as pd

    cols = {"t": fit.t, "u": fit.u, "y": fit.y, "y_sim": fit.y_sim, "y_res": fit.y - fit.y_sim,
            "window": np.repeat(np.arange(fit.n_windows), fit.window)}
    if fit.P is not None:
        for j, n in enumerate(("P1", "P2")):
            cols[n] = fit.P[:, j]
            cols[f"{n}_sim"] = fit.p_sim[:, j]
            cols[f"{n}_res"] = fit.P[:, j] - fit.p_sim[:, j]
    return pd.DataFrame(cols)


def spec_text(result: dict, controller: str | None = None, *, name: str = "identified", n: int = 64) -> str:
    """A sweep spec (``controller`` None: all three) or a tune spec (one controller, with the
    [tune] table of the robust procedure) over the identified box: every fitted parameter
    log-uniform over ``result['box']``, the given ``--set`` values fixed."""
    tune_tables = {
        "pid": ('gains = ["kp", "ki", "kd"]', "forward"),
        "bsc": ('gains = ["k1", "k2", "k3"]', "forward"),
        "wfc": ('gains = ["k1", "k2s1", "k3s1", "kI", "gamma1", "gamma2", "G1", "G2", "G3", "G4"]', "reverse"),
    }
    ctrls = [controller] if controller else ["pid", "bsc", "wfc"]
    title = f"{name}_{controller}" if controller else name
    lines = [
        f"# Written by ehss identify from {result['data']['file'] or 'a log'} (sha256 {result['data']['sha256'][:12]}):",
        "# every fitted parameter log-uniform over its identified value times exp(+-3 standard errors)",
        "# (at most a decade either way), and over a decade either way of the given guess for those the",
        f"# data do not identify: {', '.join(result['unidentified']) or 'none'}.",
        f'name = "{title}"',
        f'description = "{"robust tuning of " + controller if controller else "Monte Carlo"} over the box identified from {Path(result["data"]["file"]).name or "a log"}"',
        "seed = 11",
        f'precision = "{"float64" if controller else "float32"}"',
        "duration = 5.0", "settle = 1.0", "rate = 1000.0",
        "substeps = 3" if controller else 'substeps = "auto"',
        'sensors = "bench"',
        f"controllers = {json.dumps(ctrls)}",
        'scenarios = ["s30_025", "s30_050", "s50_025", "s50_050", "s30_050_load"]',
        "", "[sampling]", 'design = "sobol"', f"n = {16 if controller else n}", "",
    ]
    groups: dict[str, list] = {}
    for k, v in result["set"].items():
        if k not in result["box"]:
            g, _, f = k.rpartition(".")
            groups.setdefault(g, []).append(f"{f} = {v!r}")
    box = dict(result["box"])
    if "friction.Fs" in box and "friction.Fc" in box:
        # drawn independently, Fs could fall below Fc where the two boxes overlap: the spec's
        # ratio field keeps Fs >= Fc (Fs = Fc * ratio, the ratio's box from the two boxes)
        (fc_lo, fc_hi), (fs_lo, fs_hi) = box["friction.Fc"], box.pop("friction.Fs")
        box["friction.Fs_ratio"] = [max(1.0, fs_lo / fc_hi), max(1.0, fs_hi / fc_lo)]
    for k, (lo, hi) in box.items():
        g, _, f = k.rpartition(".")
        if k == "friction.Fs_ratio" and hi > lo:
            groups.setdefault(g, []).append(f'{f} = {{ dist = "uniform", low = {lo!r}, high = {hi!r} }}')
        elif hi > lo:
            groups.setdefault(g, []).append(f'{f} = {{ dist = "loguniform", low = {lo!r}, high = {hi!r} }}')
        else:
            groups.setdefault(g, []).append(f"{f} = {lo!r}")
    for g, items in groups.items():
        lines += [f"[params.{g}]", *items, ""]
    if controller:
        gains, mode = tune_tables[controller]
        lines += ["[tune]", gains, 'loss = "cvar"', "alpha = 0.5", "saturation_weight = 1.0", 'method = "nelder-mead"',
                  "max_evals = 200", "window_s = 0.1", "corners = true", "validation_n = 32",
                  "validation_corners = true", f'mode = "{mode}"', ""]
    return "\n".join(lines)


def run_identify(data, setup: Setup, names=DEFAULT_PARAMS, *, out_dir, sets=(), window_s: float = 0.05,
                 substeps: int = 4, max_rel_se: float = 0.1, log_fn=None) -> dict:
    """``ehss identify``: read and check the log, fit, and write ``out_dir``:
    identified.json, fit.parquet, identified_sweep.toml and identified_tune_{pid,bsc,wfc}.toml.

    Every input is checked before the fit; the files are written only after it succeeds.
    Returns the content of identified.json.
    """
    import time

    from .rig_log import read_log
    from .store import atomic_write_bytes, write_table_atomic

    names = check_params(names, setup)
    if not 0 < max_rel_se < 10:
        raise ParamError(f"--max-rel-se = {max_rel_se:g} is out of range: allowed (0, 10)")
    if not 0 < window_s <= 10:
        raise ParamError(f"--window-s = {window_s:g} is out of range: allowed (0, 10] s")
    if not (isinstance(substeps, int) and 1 <= substeps <= 64):
        raise ParamError(f"--substeps = {substeps!r} is out of range: allowed integers 1 .. 64")
    pl = setup.plant
    log = read_log(data, umax=float(pl.umax), stroke=float(pl.stroke), Ps=float(pl.Ps))
    t0 = time.perf_counter()
    fit = identify(log, setup, names, window_s=window_s, substeps=substeps, max_rel_se=max_rel_se, log_fn=log_fn)
    res = result_dict(fit, log, sets, max_rel_se)
    res["fit"]["seconds"] = time.perf_counter() - t0
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    import pyarrow as pa

    table = pa.Table.from_pandas(fit_frame(fit), preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), b"ehss": json.dumps(
        {"kind": "identification_fit", "data": res["data"]}).encode()})
    write_table_atomic(out / FIT_FILE, table)
    atomic_write_bytes(out / "identified_sweep.toml", spec_text(res).encode())
    for c in ("pid", "bsc", "wfc"):
        atomic_write_bytes(out / f"identified_tune_{c}.toml", spec_text(res, c).encode())
    atomic_write_bytes(out / IDENTIFIED_FILE, (json.dumps(res, indent=1) + "\n").encode())
    return res
