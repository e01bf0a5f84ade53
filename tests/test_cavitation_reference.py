"""The engine where its pressure clip is active, against an independent constrained reference.

``tests/test_reference_scipy.py`` keeps the reference's pressures strictly inside (0, Ps), so the
engine's clip never acts there. Here it must: a heavy piston (300 kg, no viscous damping)
driven by a 10 V square wave at 5 Hz outruns the valve at every reversal, so the chamber
behind it cavitates (held at Pr = 0) and the one ahead reaches the supply (held at Ps) for
tens of milliseconds each time.

The reference (``tests/_reference.py``, ``Plant.hold_projected``) integrates MODEL.md's
equations as a hybrid system: a chamber is pinned at a rail while its free derivative points
outwards and released when it points inwards, the switches located as solver events. It
shares no code with the engine.

What is required, and why each check can fail:

* the clip is active in the reference (pinned time and switch count), or the case tests nothing;
* the engine at 10 substeps (the other reference tests' count) tracks it within 1 um;
* the engine converges faster than first order from 4 to 16 substeps (error ratio at least
  8, where first order gives 4; measured 1.01, 0.18 and 0.037 um at 4, 10 and 16). Clipping
  the pressures only after each substep, as the engine did before session 33 (2026-12-23),
  gave 535, 217 and 136 um here (ratio 3.9): its RK stages extrapolated a chamber held at a
  rail beyond it, a force error of order h in every substep it stays there.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from ehss_jax.model.params import Params

from _reference import Plant
from test_reference_scipy import T, engine_open_loop

DURATION = 0.5  # s: two and a half periods, five reversals
N = int(round(DURATION / T))
U_AMP, U_FREQ = 10.0, 5.0  # V, Hz
MASS, DAMPING = 300.0, 0.0
TOL_Y = 1e-6


def _params() -> Params:
    prm = Params()
    return prm._replace(plant=prm.plant._replace(m=MASS, B=DAMPING))


def _command() -> np.ndarray:
    k = np.arange(N, dtype=np.float64)
    return U_AMP * np.sign(np.cos(2.0 * math.pi * U_FREQ * k * T))  # a half segment first: centred on y = 0


@pytest.fixture(scope="module")
def reference():
    prm = _params()
    pl = Plant(prm.plant, prm.friction)
    us = _command()
    xs = np.empty((N + 1, 6))
    xs[0] = pl.initial_state()
    held = 0.0
    switches = 0
    for k in range(N):
        xs[k + 1], _, dt_held, n_sw = pl.hold_projected(xs[k], float(us[k]), k * T, (k + 1) * T)
        held += dt_held
        switches += n_sw
    return xs, held, switches


def test_the_reference_holds_pressures_at_the_rails(reference):
    xs, held, switches = reference
    Ps = float(_params().plant.Ps)
    print(f"\n[cavitation] reference: a chamber pinned for {held:.3f} s of {DURATION:g} s, {switches} mode switches")
    assert held > 0.1 and switches >= 20, f"the clip would hardly act: {held:.3f} s pinned, {switches} switches"
    assert xs[:, 2:4].min() >= 0.0 and xs[:, 2:4].max() <= Ps
    assert np.max(np.abs(xs[:, 0])) < 0.5 * float(_params().plant.stroke)  # a real stroke, not an end stop


def test_engine_tracks_the_constrained_reference_and_converges_faster_than_first_order(reference):
    xs, _, _ = reference
    prm = _params()
    us = _command()
    err = {n: float(np.max(np.abs(np.asarray(engine_open_loop(prm, jnp.asarray(us), n))[:, 0] - xs[:, 0])))
           for n in (4, 10, 16)}
    print(f"\n[cavitation] max |dy| against the constrained reference: "
          + ", ".join(f"{n} substeps {e * 1e6:.4g} um" for n, e in err.items()))
    assert err[10] <= TOL_Y, f"10 substeps: max |dy| = {err[10]:.3e} m > {TOL_Y:g} m"
    assert err[4] >= 8.0 * err[16], (
        f"error ratio from 4 to 16 substeps {err[4] / err[16]:.2f} < 8: first-order convergence at the rails"
    )
