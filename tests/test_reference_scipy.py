"""The fixed-step engine against a tight-tolerance stiff reference solver (MODEL.md section 1).

The reference right-hand side (``tests/_reference.py``) is written independently in
plain Python from MODEL.md's equations; it does not import ``ehss_jax.plant`` or
``ehss_jax.friction``. Each 1 ms zero-order-hold interval is integrated by its own
``scipy.integrate.solve_ivp`` call (LSODA with the analytic Jacobian, rtol 1e-10,
per-state atol), restarted at every sample with the held command, so the solver
never steps across an input discontinuity.

Cases, each over 8 s at 1 kHz with the engine's nominal 10 substeps of 1e-4 s:

* open loop: a zero-order-held sine ``u = 0.2 sin(2 pi 0.5 t)`` V driving
  :func:`ehss_jax.plant.substep` in a jitted ``lax.scan``; the piston moves about
  13 mm with velocity reversals (stick phases) at every command zero crossing;
* closed loop: :func:`ehss_jax.simulate.simulate_jit` with the default PID gains,
  clean sensors and scenario ``s30_025``; the reference re-implements the discrete
  PID law of ``controllers/pid.py`` on its own sampled position.

Both with the nominal friction (sigma0 = 1e4 N/m) and with a stiff bristle
(sigma0 = 1e8 N/m, other friction values unchanged). Requirement: max |dy| <= 1 um
at every sample over 8 s. The engine clips pressures to [0, Ps] after each
substep; the tests assert the reference pressures stay strictly inside (0, Ps), so
that clip is inactive and the comparison is on the same equations.

Run with ``pytest -s`` to see the achieved errors.
"""

from __future__ import annotations

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ehss_jax.model import plant as plant_mod
from ehss_jax.model.params import SENSOR_PRESETS, Params, PIDGains, SimConfig
from ehss_jax.model.scenarios import SCENARIOS
from ehss_jax.simulate import TRAJ_FIELDS, simulate_jit

from _reference import ATOL, RTOL, Plant

DURATION = 8.0  # s (the requirement: over 8 s)
RATE = 1000.0  # Hz
SUBSTEPS = 10
T = 1.0 / RATE
N = int(round(DURATION * RATE))
TOL_Y = 1e-6  # m
U_AMP, U_FREQ = 0.2, 0.5  # open-loop command [V], [Hz]

SIGMA0 = {"nominal": None, "sigma0_1e8": 1e8}
STATE_NAMES = ("y", "v", "P1", "P2", "z", "xv")


def _params(case: str, sensors=None) -> Params:
    prm = Params() if sensors is None else Params(sensors=sensors)
    s0 = SIGMA0[case]
    if s0 is not None:
        prm = prm._replace(friction=prm.friction._replace(sigma0=s0))
    return prm


def _open_loop_command() -> np.ndarray:
    k = np.arange(N, dtype=np.float64)
    return U_AMP * np.sin(2.0 * math.pi * U_FREQ * k * T)


# --- engine side -------------------------------------------------------------


@functools.partial(jax.jit, static_argnames="substeps")
def engine_open_loop(prm: Params, us_seq, substeps: int = SUBSTEPS):
    """States at t_k = k T, k = 0..len(us_seq) (one more row than commands), command us_seq[k]
    held over sample k (also the open-loop engine of tests/test_cavitation_reference.py)."""
    prm = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), prm)
    x0 = plant_mod.initial_state(prm, jnp.float64)
    h = T / substeps

    def body(x, kus):
        k, us = kus
        t = k.astype(jnp.float64) * T

        def sub(j, xs):
            return plant_mod.substep(xs, us, t + j.astype(jnp.float64) * h, h, 0.0, prm, prm.plant.m)

        x1 = jax.lax.fori_loop(0, substeps, sub, x)
        return x1, x1

    ks = jnp.arange(us_seq.shape[0], dtype=jnp.int32)
    _, xs = jax.lax.scan(body, x0, (ks, us_seq))
    return jnp.concatenate([x0[None, :], xs], axis=0)


# --- reference side ------------------------------------------------------------


class _Tracker:
    """Integrates ZOH intervals with the reference and tracks the pressure range it visits."""

    def __init__(self, prm: Params):
        assert prm.load == type(prm.load)(), "the reference models d = 0 only"
        self.pl = Plant(prm.plant, prm.friction)
        self.p_min = math.inf
        self.p_max = -math.inf
        self.nfev = 0

    def hold(self, x0, us, t0, t1):
        fun, jac = self.pl.make_rhs(us)
        sol = solve_ivp(fun, (t0, t1), x0, method="LSODA", rtol=RTOL, atol=ATOL, jac=jac)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed on [{t0}, {t1}]: {sol.message}")
        P = sol.y[2:4]  # every accepted step, not only the sample ends
        self.p_min = min(self.p_min, float(P.min()))
        self.p_max = max(self.p_max, float(P.max()))
        self.nfev += sol.nfev
        return sol.y[:, -1]

    def pressure_text(self):
        return f"reference P in [{self.p_min / 1e6:.4f}, {self.p_max / 1e6:.4f}] MPa"

    def check_pressures(self):
        Ps = self.pl.Ps
        assert 0.0 < self.p_min and self.p_max < Ps, (
            f"reference pressures left (0, Ps): range [{self.p_min:.6g}, {self.p_max:.6g}] Pa, Ps = {Ps:g}; "
            "the engine's pressure clip would be active and the comparison unfair"
        )


def _reference_open_loop(prm: Params, us_seq: np.ndarray):
    tr = _Tracker(prm)
    xs = np.empty((N + 1, 6))
    xs[0] = tr.pl.initial_state()
    for k in range(N):
        xs[k + 1] = tr.hold(xs[k], float(us_seq[k]), k * T, (k + 1) * T)
    return xs, tr


def _reference_pid(prm: Params, gains: PIDGains, scenario):
    """The discrete PID of controllers/pid.py on the reference's own sampled y (clean sensors)."""
    tr = _Tracker(prm)
    kp, ki, kd, tf = (float(g) for g in gains)
    umax_ctrl = float(prm.plant.umax)  # the controller's nominal model shares the paper's umax
    amp, freq = float(scenario.amp), float(scenario.freq)
    assert float(scenario.amp2) == 0.0 and float(scenario.offset) == 0.0 and float(scenario.mass_factor) == 1.0
    w = 2.0 * math.pi * freq
    sgn = lambda a: (a > 0.0) - (a < 0.0)  # noqa: E731
    integ = d_f = e_prev = 0.0
    xs = np.empty((N + 1, 6))
    us_log = np.empty(N)
    xs[0] = tr.pl.initial_state()
    for k in range(N):
        t = k * T
        e = amp * math.sin(w * t) - xs[k, 0]
        d_f = d_f + T / (tf + T) * ((e - e_prev) / T - d_f)
        u = kp * e + ki * integ + kd * d_f
        if abs(u) < umax_ctrl or sgn(e) != sgn(u):
            integ += e * T
        e_prev = e
        us_log[k] = u
        xs[k + 1] = tr.hold(xs[k], tr.pl.sat(u), t, t + T)
    return xs, us_log, tr


# --- reporting ---------------------------------------------------------------


def _diagnose(label: str, t: np.ndarray, eng: np.ndarray, ref: np.ndarray) -> str:
    """One line per state: max |diff|, where, and when |dy| first exceeded the bound."""
    d = np.abs(eng - ref)
    lines = [f"{label}:"]
    for i, name in enumerate(STATE_NAMES[: eng.shape[1]]):
        j = int(np.argmax(d[:, i]))
        scale = float(np.max(np.abs(ref[:, i]))) or 1.0
        lines.append(f"  {name:>2}: max |diff| = {d[j, i]:.3e} at t = {t[j]:.3f} s (rel. to max |ref| {d[j, i] / scale:.2e})")
    over = np.nonzero(d[:, 0] > TOL_Y)[0]
    if over.size:
        lines.append(f"  |dy| first exceeds {TOL_Y:g} m at t = {t[over[0]]:.3f} s")
    return "\n".join(lines)


# --- sanity of the reference itself ------------------------------------------------


@pytest.mark.parametrize("case", list(SIGMA0))
def test_reference_jacobian_matches_finite_differences(case):
    pl = Plant(_params(case).plant, _params(case).friction)
    zs = float(_params(case).friction.Fs) / float(_params(case).friction.sigma0)
    for x in (
        np.array([2e-3, 4e-3, 3.7e6, 3.3e6, 0.4 * zs, 0.3]),
        np.array([-1e-3, -2e-3, 3.2e6, 3.8e6, -0.7 * zs, -0.2]),
        np.array([1e-3, 1e-4, 3.5e6, 3.5e6, 0.9 * zs, 0.01]),
    ):
        fun, jac = pl.make_rhs(0.25)
        J = jac(0.0, x)
        Jn = np.empty((6, 6))
        for i in range(6):
            hh = 1e-6 * max(abs(x[i]), 1e-9)
            xp, xm = x.copy(), x.copy()
            xp[i] += hh
            xm[i] -= hh
            Jn[:, i] = (np.asarray(fun(0.0, xp)) - np.asarray(fun(0.0, xm))) / (2.0 * hh)
        np.testing.assert_allclose(J, Jn, rtol=1e-5, atol=1e-6 * np.abs(Jn).max())


@pytest.mark.slow  # a check of the reference itself, not of the engine: 2200 solver calls, about 12 s
def test_reference_lsoda_agrees_with_radau():
    """The two stiff methods agree far below the 1 um bound (stiff bristle, first 1.1 s,
    which includes the first velocity reversal and stick phase at t = 1 s)."""
    prm = _params("sigma0_1e8")
    pl = Plant(prm.plant, prm.friction)
    us_seq = _open_loop_command()
    n = 1100
    xa = xb = pl.initial_state()
    worst = 0.0
    for k in range(n):
        fun, jac = pl.make_rhs(float(us_seq[k]))
        span = (k * T, (k + 1) * T)
        xa = solve_ivp(fun, span, xa, method="LSODA", rtol=RTOL, atol=ATOL, jac=jac).y[:, -1]
        xb = solve_ivp(fun, span, xb, method="Radau", rtol=RTOL, atol=ATOL, jac=jac).y[:, -1]
        worst = max(worst, abs(xa[0] - xb[0]))
    print(f"\n[reference] LSODA vs Radau, sigma0 = 1e8, {n} intervals: max |dy| = {worst:.3e} m")
    assert worst < 1e-9


# --- the requirement -------------------------------------------------------------


@pytest.mark.parametrize("case", list(SIGMA0))
def test_open_loop_matches_stiff_reference(case):
    prm = _params(case)
    us_seq = _open_loop_command()
    t0 = time.perf_counter()
    eng = np.asarray(engine_open_loop(prm, jnp.asarray(us_seq)))
    t1 = time.perf_counter()
    ref, tr = _reference_open_loop(prm, us_seq)
    t2 = time.perf_counter()

    tr.check_pressures()
    t = np.arange(N + 1) * T
    y_ref = ref[:, 0]
    # The excitation must be meaningful: a few mm, velocity reversals, well inside the stroke.
    assert 2e-3 < np.ptp(y_ref) and np.max(np.abs(y_ref)) < 0.5 * float(prm.plant.stroke)
    assert np.count_nonzero(np.diff(np.sign(ref[:, 1])) != 0) >= 2 * int(DURATION * U_FREQ) - 1
    assert np.all(np.isfinite(eng))

    err = float(np.max(np.abs(eng[:, 0] - y_ref)))
    info = _diagnose(f"open loop, {case}", t, eng, ref)
    print(
        f"\n[open loop, {case}] max |dy| = {err:.3e} m over {DURATION:g} s "
        f"(y range {y_ref.min() * 1e3:.3f}..{y_ref.max() * 1e3:.3f} mm; engine {t1 - t0:.1f} s, "
        f"reference {t2 - t1:.1f} s, {tr.nfev} RHS evaluations; {tr.pressure_text()})\n{info}"
    )
    assert err <= TOL_Y, f"max |dy| = {err:.3e} m > {TOL_Y:g} m\n{info}"


@pytest.mark.parametrize("case", list(SIGMA0))
def test_closed_loop_pid_matches_stiff_reference(case):
    prm = _params(case, sensors=SENSOR_PRESETS["clean"])
    gains = PIDGains()
    scenario = SCENARIOS["s30_025"]
    cfg = SimConfig(duration=DURATION, rate=RATE, substeps=SUBSTEPS, record_every=1, precision="float64")
    t0 = time.perf_counter()
    res = simulate_jit("pid", gains, prm, scenario, jax.random.PRNGKey(0), cfg)
    traj = np.asarray(res.trajectory)
    t1 = time.perf_counter()
    ref, u_ref, tr = _reference_pid(prm, gains, scenario)
    t2 = time.perf_counter()

    tr.check_pressures()
    col = {name: i for i, name in enumerate(TRAJ_FIELDS)}
    assert traj.shape == (N, len(TRAJ_FIELDS))
    t = traj[:, col["t"]]
    np.testing.assert_allclose(t, np.arange(N) * T, rtol=0, atol=1e-12)
    assert not bool(res.metrics.diverged)
    eng = traj[:, [col[n] for n in STATE_NAMES]]
    ref = ref[:N]
    assert np.max(np.abs(ref[:, 0])) < 0.5 * float(prm.plant.stroke)

    err = float(np.max(np.abs(eng[:, 0] - ref[:, 0])))
    du = float(np.max(np.abs(traj[:, col["u"]] - u_ref)))
    e_track = float(np.max(np.abs(traj[:, col["e"]])))
    info = _diagnose(f"PID s30_025, {case}", t, eng, ref) + f"\n   u: max |diff| = {du:.3e} V"
    print(
        f"\n[closed-loop PID, {case}] max |dy| = {err:.3e} m over {DURATION:g} s "
        f"(tracking error up to {e_track * 1e3:.3f} mm; engine {t1 - t0:.1f} s, reference {t2 - t1:.1f} s, "
        f"{tr.nfev} RHS evaluations; {tr.pressure_text()})\n{info}"
    )
    assert err <= TOL_Y, f"max |dy| = {err:.3e} m > {TOL_Y:g} m\n{info}"
