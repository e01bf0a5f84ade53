"""The documented procedure behind the shipped "nominal" gain set (the defaults before the
robust set), applied equally to every controller.

Procedure (one seed, the same budget for each controller):

1. Search space: each tuned gain log-uniform over a box of decades (:data:`SPACES`);
   the same box for gains the backstepping designs share (k1, k2, k3).
2. Round 1: ``n`` scrambled Sobol points (``scipy.stats.qmc``) over the whole box.
   Round 2: ``n`` Sobol points in a box of +-``shrink`` decades around the round-1
   winner (clipped to the original box). Total budget ``2n`` candidates.
3. Each candidate runs all five paper scenarios with ``bench`` sensors, the nominal
   plant, 8 s, with the noise of Table 2's rows (``simulate.row_key(seed, 0, scenario
   index)``) for every candidate (common random numbers).
4. Feasible: no divergence and no valve saturation (``sat_frac == 0`` and
   ``u_peak < umax``) in any of the five scenarios.
5. Objective: RMSE on ``s30_025`` (the paper's first scenario). The winner is the
   feasible candidate with the lowest objective.

This is a derivative-free search of the kind the paper's "tuned to its best
performance" suggests; gradient tuning through the loop is a separate tool.
"""

from __future__ import annotations

import datetime
import time
from typing import NamedTuple

import jax
import numpy as np
from scipy.stats import qmc

from ..model.params import GAINS_TYPES, SENSOR_PRESETS, Setup, SimConfig
from .gains import paper
from ..model.scenarios import SCENARIOS
from ..simulate import block_program, specialise


class Space(NamedTuple):
    names: tuple  # searched coordinates
    lo: tuple  # log10 lower bounds
    hi: tuple  # log10 upper bounds


SPACES = {
    "pid": Space(("kp", "ki", "kd"), (1.0, 0.0, -3.0), (4.0, 5.0, 1.5)),
    "bsc": Space(("k1", "k2", "k3"), (0.0, 1.0, 0.0), (3.0, 5.0, 3.5)),
    "wfc": Space(
        ("k1", "k2", "k3", "kI", "gamma1", "gamma2", "G1", "G2", "G3", "G4"),
        (0.0, 1.0, 0.0, -1.0, -4.0, -6.0, 0.0, -2.0, -2.0, -3.0),
        (3.0, 5.0, 3.5, 4.0, 2.0, 1.0, 8.0, 5.0, 5.0, 3.0),
    ),
}
OBJECTIVE_SCENARIO = "s30_025"


def to_gains(controller: str, base, values: dict[str, np.ndarray]):
    """Map searched coordinates to a (batched) gains pytree; k2/k3 of w/FC split evenly."""
    fields = dict(values)
    if controller == "wfc":
        k2, k3 = fields.pop("k2"), fields.pop("k3")
        fields.update(k2s1=k2 / 2, k2s2=k2 / 2, k3s1=k3 / 2, k3s2=k3 / 2)
    return base._replace(**fields)


def evaluate(controller: str, gains, setup: Setup, config: SimConfig, seed: int = 0):
    """Metrics of a batch of gains on all five scenarios: dict scenario -> Metrics (numpy)."""
    n = np.shape(jax.tree_util.tree_leaves(gains)[0])[0]
    config = specialise(config, setup.params)
    out = {}
    for i, (sid, sc) in enumerate(SCENARIOS.items()):
        # every candidate is row (sample 0, scenario i): common random numbers, the table's noise
        ids, cids = np.zeros(n, np.int32), np.full(n, i, np.int32)
        res = block_program(controller, config, (gains, setup.params, sc, setup.model), ids, cids, seed)
        out[sid] = jax.tree_util.tree_map(np.asarray, res.metrics)
    return out


def _score(metrics: dict, umax: float):
    feasible = np.ones_like(metrics[OBJECTIVE_SCENARIO].rmse_mm, dtype=bool)
    for m in metrics.values():
        feasible &= (~m.diverged.astype(bool)) & (m.sat_frac == 0) & (m.u_peak < umax) & np.isfinite(m.rmse_mm)
    obj = np.where(feasible, metrics[OBJECTIVE_SCENARIO].rmse_mm, np.inf)
    return obj, feasible


def search(controller: str, n: int = 256, seed: int = 0, shrink: float = 0.5, setup: Setup | None = None,
           config: SimConfig = SimConfig(), log=print):
    """Run the two-round search for one controller.

    Returns:
        (best gains pytree, info dict with the objective, feasibility counts and timing).
    """
    setup = (setup or paper(default_gains=False))._replace(sensors=SENSOR_PRESETS["bench"])
    space = SPACES[controller]
    base = GAINS_TYPES[controller]()
    lo, hi = np.array(space.lo), np.array(space.hi)
    umax = float(setup.plant.umax)
    best_log, best_obj, n_feasible, t0 = None, np.inf, 0, time.time()
    for rnd in range(2):
        if rnd == 1 and best_log is None:
            log(f"  {controller}: no feasible candidate in round 1; round 2 searches the full box again")
        r_lo, r_hi = (lo, hi) if best_log is None else (np.maximum(lo, best_log - shrink), np.minimum(hi, best_log + shrink))
        pts = qmc.Sobol(len(space.names), scramble=True, seed=seed + 7919 * rnd).random(n)
        logs = r_lo + pts * (r_hi - r_lo)
        vals = {name: 10.0 ** logs[:, j] for j, name in enumerate(space.names)}
        gains = to_gains(controller, base, vals)
        gains = jax.tree_util.tree_map(lambda x: np.broadcast_to(np.asarray(x, float), (n,)), gains)
        metrics = evaluate(controller, gains, setup, config, seed)
        obj, feas = _score(metrics, umax)
        n_feasible += int(feas.sum())
        i = int(np.argmin(obj))
        if obj[i] < best_obj:
            best_obj, best_log = float(obj[i]), logs[i]
        log(f"  {controller} round {rnd + 1}: {int(feas.sum())}/{n} feasible, best RMSE so far {best_obj:.4g} mm")
    if best_log is None:
        raise RuntimeError(f"{controller}: no feasible gains found in the search box")
    best = to_gains(controller, base, {name: float(10.0 ** best_log[j]) for j, name in enumerate(space.names)})
    info = dict(objective_rmse_mm=best_obj, candidates=2 * n, feasible=n_feasible, wall_s=round(time.time() - t0, 1))
    return best, info


def search_all(n: int = 256, seed: int = 0, config: SimConfig = SimConfig(), log=print):
    """Search every controller with the same budget; returns (Setup with the gains, meta dict)."""
    setup = paper(default_gains=False)
    meta = {
        "procedure": (
            "ehss_jax.gain_search: per controller, 2 rounds x {n} scrambled Sobol candidates, log-uniform "
            "over the box in SPACES (round 2: +-{s} decades around the round-1 best); each candidate runs the "
            "5 paper scenarios, bench sensors, nominal plant, {d:g} s at {r:g} Hz x {k} substeps, {p}; "
            "feasible = no divergence and no valve saturation in any scenario; objective = RMSE on s30_025; "
            "seed {seed}."
        ).format(n=n, s=0.5, d=config.duration, r=config.rate, k=config.substeps, p=config.precision, seed=seed),
        "command": f"ehss search-gains --n {n} --seed {seed}",
        "date": datetime.date.today().isoformat(),
        "jax": jax.__version__,
        "results": {},
    }
    for ctrl in GAINS_TYPES:
        best, info = search(ctrl, n=n, seed=seed, config=config, log=log)
        setup = setup._replace(**{ctrl: best})
        meta["results"][ctrl] = info
    return setup, meta
