"""Tracking metrics accumulated inside the scan (MODEL.md section 5), no trajectory stored.

The accumulator is one small array; the mean and variance use Welford's update,
which is stable in float32 over long runs (a naive sum of squares minus squared
mean cancels catastrophically when the mean is small compared with the spread).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

# Accumulator layout: B1..B4 count the samples each adaptive estimate theta^_i spends at a
# projection bound (w/FC only); SUM_DU2 sums the squared sample-to-sample change of the command.
N, SUM_E2, MEAN, M2, MAX_ABS, MIN_E, MAX_E, SUM_U2, MAX_U, N_SAT, B1, B2, B3, B4, SUM_DU2 = range(15)
SIZE = 15


class Metrics(NamedTuple):
    """Per-run results. Tracking error e = x1d - y (true position) after the settling window.

    Attributes:
        ptp_mm: peak-to-peak of e (the paper's "Error" column) [mm].
        mse_mm2: mean square error [mm^2].
        rmse_mm: root mean square error [mm].
        me_mm: maximum |e| [mm].
        sigma_mm: standard deviation of e [mm].
        mean_mm: mean of e [mm].
        u_rms: RMS of the valve command [V].
        u_peak: peak |valve command| [V].
        sat_frac: fraction of samples with the command beyond saturation [-].
        du_rms: RMS of the command's change from one control sample to the next [V]. Not a
            paper metric: it exposes valve chatter. A loop that limit-cycles at 100 Hz inside
            the valve's range keeps a small RMSE (the cylinder filters it) and no saturation,
            yet its command swings by volts every sample (benchmarks/RESULTS.md, session 15).
        diverged: True when the state became non-finite or left the stroke.
        t_diverge: time of divergence [s] (NaN if none).
        th1_bound_frac .. th4_bound_frac: share of the metric window's samples in which the
            adaptive estimate theta^_i sat at its projection bound (MODEL.md section 3: a
            per-variation flag of adaptation driven to its bounds); NaN for controllers
            without estimates (PID, BSC).
        theta_at_bound: True when some estimate reached a bound in the window (False for
            controllers without estimates).
    """

    ptp_mm: Any
    mse_mm2: Any
    rmse_mm: Any
    me_mm: Any
    sigma_mm: Any
    mean_mm: Any
    u_rms: Any
    u_peak: Any
    sat_frac: Any
    du_rms: Any
    diverged: Any
    t_diverge: Any
    th1_bound_frac: Any
    th2_bound_frac: Any
    th3_bound_frac: Any
    th4_bound_frac: Any
    theta_at_bound: Any


def init(dtype):
    acc = jnp.zeros(SIZE, dtype=dtype)
    return acc.at[MIN_E].set(jnp.inf).at[MAX_E].set(-jnp.inf)


def update(acc, e, u, umax, w, at_bound=None, du=None):
    """Add sample (e [m], u [V]) with weight w (1: counted, 0: ignored).

    ``at_bound``: (4,) booleans, estimate i at a projection bound this sample (None: no estimates).
    ``du``: the command's change since the previous control sample [V] (None: 0).
    """
    wf = w.astype(acc.dtype)
    n = acc[N] + wf
    delta = e - acc[MEAN]
    mean = acc[MEAN] + wf * delta / jnp.maximum(n, 1.0)
    m2 = acc[M2] + wf * delta * (e - mean)
    return jnp.stack([
        n,
        acc[SUM_E2] + wf * e * e,
        mean,
        m2,
        jnp.where(w, jnp.maximum(acc[MAX_ABS], jnp.abs(e)), acc[MAX_ABS]),
        jnp.where(w, jnp.minimum(acc[MIN_E], e), acc[MIN_E]),
        jnp.where(w, jnp.maximum(acc[MAX_E], e), acc[MAX_E]),
        acc[SUM_U2] + wf * u * u,
        jnp.where(w, jnp.maximum(acc[MAX_U], jnp.abs(u)), acc[MAX_U]),
        acc[N_SAT] + wf * (jnp.abs(u) > umax).astype(acc.dtype),
        *(acc[B1 + i] if at_bound is None else acc[B1 + i] + wf * at_bound[i].astype(acc.dtype) for i in range(4)),
        acc[SUM_DU2] if du is None else acc[SUM_DU2] + wf * du * du,
    ])


def finalize(acc, diverged, t_diverge, estimates: bool = False) -> Metrics:
    """Metrics in mm / V; NaN for every metric of a diverged run.

    ``estimates`` (static): the controller has adaptive estimates, so the bound shares are defined.
    """
    n = jnp.maximum(acc[N], 1.0)
    mse = acc[SUM_E2] / n
    nan = jnp.nan
    bad = diverged | (acc[N] < 1)

    def g(v):
        return jnp.where(bad, nan, v)

    return Metrics(
        ptp_mm=g(1e3 * (acc[MAX_E] - acc[MIN_E])),
        mse_mm2=g(1e6 * mse),
        rmse_mm=g(1e3 * jnp.sqrt(mse)),
        me_mm=g(1e3 * acc[MAX_ABS]),
        sigma_mm=g(1e3 * jnp.sqrt(jnp.maximum(acc[M2] / n, 0.0))),
        mean_mm=g(1e3 * acc[MEAN]),
        u_rms=g(jnp.sqrt(acc[SUM_U2] / n)),
        u_peak=g(acc[MAX_U]),
        sat_frac=g(acc[N_SAT] / n),
        du_rms=g(jnp.sqrt(acc[SUM_DU2] / n)),
        diverged=diverged,
        t_diverge=jnp.where(diverged, t_diverge, nan),
        **{f"th{i + 1}_bound_frac": g(acc[B1 + i] / n) if estimates else jnp.full_like(acc[N], nan)
           for i in range(4)},
        theta_at_bound=(~bad) & (acc[B1] + acc[B2] + acc[B3] + acc[B4] > 0) if estimates else jnp.zeros_like(diverged),
    )
