"""Tuning of controller gains, robustly over a batch of plants, by gradients through the closed loop
or by the derivative-free methods it is measured against.

A tune spec is a sweep spec (plants, scenarios, sensors, horizon) for exactly one
controller plus a ``[tune]`` table: which gains to tune, their bounds, the loss, the
method and its budget. The procedure:

1. Training batch: the spec's plant variations x scenarios (``spec.rows``); validation
   batch: the same design with another seed (different plants and noise), held out. With
   ``corners`` (``validation_corners``) the box's directed corners join the training
   (validation) plants: a design meant for the whole box is judged at its extremes too.
   With ``plants`` (``ehss worst`` output directories) the plants a worst-case search found
   for this controller train too, on every scenario: one round of min-max design.
2. Parameters: the tuned gains in log space, ``gain = exp(phi)``, clipped to
   ``[log lo, log hi]`` (positive gains, bounds respected).
3. Loss over the batch of per-run errors r_i [mm]: the RMSE plus ``chatter_weight`` times
   the run's chatter ``umax * tanh(du_rms / umax)`` [V] (du_rms, the command's
   sample-to-sample change, which a limit cycle inside the valve's range drives to volts
   while the RMSE stays small; bounded at umax, so that the kilovolts a loop far off
   commands cannot swamp the tracking error; 0 by default), a diverged run counting as
   ``diverge_penalty_mm``: ``mse`` mean of r^2, ``rmse`` mean of r, or
   ``cvar`` the mean of the worst (1 - alpha) share (robust design); plus optional penalties
   ``effort_weight * mean(u_rms^2)`` and ``saturation_weight * mean(log1p(relu(u_peak/umax - 1))^2)``.
4. Gradient (methods gradient and adam): forward mode (``jax.jacfwd``, one tangent per
   tuned gain; memory flat in the horizon; a diverged run's tangents are discarded by the
   ``where`` that penalises it) or reverse mode (``jax.grad`` through a
   ``jax.checkpoint``-ed scan), optionally truncated to a sensitivity window (a runtime
   argument, so one compiled program serves every window); non-finite entries zeroed.
   Quantisation passes gradients straight through, or, for method gradient with
   ``quantiser = "noise"``, the gradient is that of the quantiser's additive-noise model
   (:func:`ehss_jax.model.sensors.quantiser_as_noise`), the value still the quantised
   loop's; |x2| and square roots are smooth or guarded in the model itself. Method gradient
   caps each run's derivative at ``log_sensitivity_cap`` times its contribution to the loss
   (:func:`_capped_gradient`): the few runs whose error is rough at small scale otherwise set
   the batch's direction. Method gradient with ``stability`` (the default) makes it
   stability-informed: a run whose frozen linearised loop grows (:mod:`ehss_jax.stability`)
   takes its stabilising direction instead of its pathwise derivative (:func:`_stabilising`).
   With ``pathwise_fallback`` (the default) the plain pathwise gradient is the method's
   second field: the frozen linearisation is only a proxy (on w/FC a third of the runs at
   good designs grow by it with RMSEs of 0.03 mm), so where the informed field's steps fail
   (or only its sign step helps) the plain one is tried, and kept while it gives steps
   (benchmarks/RESULTS.md, sessions 11 and 12).
5. Candidate starts (``starts``: gains files or shipped sets): each is evaluated once on
   the training batch, charged to the budget, and the method begins from the best of
   them and ``init``. A BSC design is also a w/FC start, through the nesting (w/FC with
   BSC's k1, k2, k3 and its integral and adaptation gains at a tenth of their initial
   values: switched on a little, not off at their bounds, where no method moved them).
   A file with no w/FC gains gives that start by itself; ``{ gains = "nominal", from =
   "bsc" }`` takes a set's BSC design even where it holds w/FC gains too (on a box of
   heavy masses and slow valves the nominal w/FC gains started at a training loss of 72 mm,
   the nested nominal BSC design at 0.10 mm: benchmarks/RESULTS.md, session 37).
6. The method (:mod:`.optimisers`) runs on a budgeted problem: wall time after
   compilation (``budget_s``) and/or training-batch evaluations (``max_evals``; a gradient
   counts :func:`nominal_grad_cost` of them). The result is the best training incumbent;
   the validation batch only measures it, every tenth of the budget and at the end.
   Method ``none`` tunes nothing: it scores ``init`` alone (not the candidate starts), so
   that a given design gets the figures of a tuned one on the same batches. Its start may
   come from a gains file or shipped set (``load_tune``'s ``gains_files``, the CLI's
   ``--gains``), whose provenance the summary keeps (``start_provenance``).

References:
    optax documentation (chain, clip_by_global_norm, adam, schedules); scipy.optimize
    (Nelder-Mead); N. Hansen, the ``cma`` package (CMA-ES).
"""

from __future__ import annotations

import datetime
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._platform import usable_cores
from .._version import __version__
from .gains import write_gains_file
from ..model.params import FIELDS, GAINS_TYPES, SimConfig, suggest
from ..model.sensors import quantiser_as_noise
from ..simulate import ENGINE_REVISION, evaluate
from . import schema
from .schema import Key, SpecError, check, check_table
from .spec import Spec
from .variations import rows, setup_from_columns
from .store import atomic_write_bytes

LOSSES, OPTIMIZERS, SCHEDULES, MODES = schema.LOSSES, schema.OPTIMIZERS, schema.SCHEDULES, schema.MODES


@dataclass
class TuneConfig:
    controller: str
    gains: list
    init: dict = field(default_factory=dict)
    bounds: dict = field(default_factory=dict)  # name -> (lo, hi)
    loss: str = "rmse"
    alpha: float = 0.8
    effort_weight: float = 0.0
    saturation_weight: float = 1.0
    diverge_penalty_mm: float = 100.0
    chatter_weight: float = 0.0  # mm of a run's error per V of its bounded du_rms (module docstring, item 3)
    optimizer: str = "adam"
    learning_rate: float = 0.05
    schedule: str = "cosine"
    steps: int = 100
    clip: float = 1.0
    validation_n: int = 16
    mode: str = "forward"
    checkpoint_every: int = 0
    method: str = "gradient"
    budget_s: float | None = None
    max_evals: float | None = None
    window_s: float = 0.1
    sign_step: float = 0.1  # method gradient: the sign step per gain when the quasi-Newton step fails
    expand: bool = False  # method gradient: a step that lowers the loss is doubled while that lowers it more
    batch_trials: bool = False  # gradient: each line search's first trials, cmaes: its population, in batched passes
    stability: bool = True  # method gradient: stability-informed per-run gradients (make_runs)
    unstable_efolds: float = 1.0  # method gradient with stability: the growth x duration above which a run is unstable
    quantiser: str = "straight-through"  # method gradient: the quantiser's derivative ("noise": _smoothed)
    log_sensitivity_cap: float = 50.0  # method gradient: a run's derivative at most this times its value (_capped_gradient)
    pathwise_fallback: bool = True  # method gradient with stability: the plain gradient where the informed one fails
    corners: bool = False
    validation_corners: bool = False  # the verdict covers the box's directed corners too
    starts: list = field(default_factory=list)  # [(label, {gain: value})]: candidate starts besides init
    plants: list = field(default_factory=list)  # [{parameter path: value}]: extra training plants (ehss worst's)
    start_provenance: dict = field(default_factory=dict)  # how the start's gains were made, where a file gave them


def tune_config(spec: Spec) -> TuneConfig:
    """Validate the ``[tune]`` table of a parsed spec.

    Raises:
        SpecError: naming the offending field and the allowed values.
    """
    if spec.tune is None:
        raise SpecError("a tune spec needs a [tune] table")
    if len(spec.controllers) != 1:
        raise SpecError(f"controllers: a tune spec tunes exactly one controller, got {spec.controllers}")
    ctrl = spec.controllers[0]
    t = spec.tune
    t = check_table("tune", t, schema.TUNE)  # types, ranges and choices (schema.TUNE)
    fields = GAINS_TYPES[ctrl]._fields
    names = t.get("gains")
    if not names:
        raise SpecError(f"tune.gains: list the {ctrl} gains to tune, from {', '.join(fields)}")
    for i, n in enumerate(names):
        if n not in fields:
            raise SpecError(f"tune.gains[{i}]: unknown {ctrl} gain {n!r}{suggest(str(n), fields)}; "
                            f"allowed: {', '.join(fields)}")
    if len(set(names)) != len(names):
        raise SpecError("tune.gains: a gain is listed twice")
    cfg = TuneConfig(controller=ctrl, gains=list(names))
    for k, v in t.items():
        if k not in ("gains", "init", "bounds", "starts", "plants"):
            setattr(cfg, k, v)
    base = spec.gains[ctrl]
    for n, v in t.get("init", {}).items():
        if n not in names:
            raise SpecError(f"tune.init.{n}: only tuned gains take an initial value ({', '.join(names)})")
        v = check(f"tune.init.{n}", v, Key(float, 0.0, lo_open=True))
        cfg.init[n] = v
    for n in names:
        v0 = cfg.init.get(n, float(getattr(base, n)))
        if not v0 > 0:
            raise SpecError(f"tune.init.{n}: {ctrl}.{n} starts at {v0:g}; gains are tuned in log space, "
                            "so give a positive initial value under [tune.init]")
        cfg.init[n] = v0
        spec_f = FIELDS[ctrl][n]
        lo, hi = v0 / 1e3, v0 * 1e3
        if n in t.get("bounds", {}):
            b = t["bounds"][n]
            if not (isinstance(b, list) and len(b) == 2):
                raise SpecError(f"tune.bounds.{n}: expected [low, high]")
            lo, hi = (check(f"tune.bounds.{n}[{i}]", x, Key(float)) for i, x in enumerate(b))
        if not (lo > 0 and hi > lo):
            raise SpecError(f"tune.bounds.{n} = [{lo:g}, {hi:g}]: need 0 < low < high")
        if hi > spec_f.hi or not lo <= v0 <= hi:
            raise SpecError(f"tune.bounds.{n} = [{lo:g}, {hi:g}] must contain the initial value {v0:g} "
                            f"and stay within {ctrl}.{n}'s range")
        cfg.bounds[n] = (lo, hi)
    for n in t.get("bounds", {}):
        if n not in names:
            raise SpecError(f"tune.bounds.{n}: not a tuned gain ({', '.join(names)})")
    for i, ref in enumerate(t.get("plants", [])):
        cfg.plants += _found_plants(f"tune.plants[{i}]", ref, ctrl)
    for i, ref in enumerate(t.get("starts", [])):
        cfg.starts.append(_start_from(f"tune.starts[{i}]", ref, ctrl, base, cfg))
    if cfg.method not in ("adam", "none") and cfg.budget_s is None and cfg.max_evals is None:
        raise SpecError(f"tune.budget_s or tune.max_evals: method {cfg.method} needs a budget "
                        "(wall seconds after compilation, or training-batch evaluations)")
    n_steps = spec.n_steps
    if cfg.mode == "reverse":
        if cfg.checkpoint_every == 0:
            cfg.checkpoint_every = divisor_near(n_steps, math.sqrt(n_steps))
        elif n_steps % cfg.checkpoint_every:
            raise SpecError(f"tune.checkpoint_every = {cfg.checkpoint_every} must divide the {n_steps} samples")
    return cfg


# w/FC nests BSC (MODEL.md): with kI and the adaptation gains at zero and BSC's k1, k2, k3
# (w/FC splits k2 and k3 into two summed parts), it is BSC plus the nominal friction
# compensation. So a BSC design is a w/FC start: its gains, with w/FC's own parts switched on
# only a little, at NESTED_OWN_SHARE of their initial values (clipped to the box). Not at their
# lower bounds: there a gain is all but off, its log-derivative vanishes (1e-7 to 2e-3 on
# robust_wfc, against 1e-2 to 0.4 for k1, k2s1, k3s1), and no method moved it. Gradient,
# Nelder-Mead and CMA-ES all tuned robust_wfc better from a tenth than from the bounds
# (validation 0.263 / 0.268 / 0.259 against 0.302 / 0.471 / 0.264; benchmarks/RESULTS.md,
# session 13), at a start loss 0.8 % above the bounds'.
_NESTED = {"wfc": "bsc"}
NESTED_OWN_SHARE = 0.1


def _start_from(where: str, ref, ctrl: str, base, cfg: TuneConfig) -> tuple[str, dict]:
    """(label, tuned gains) of a candidate start given by a gains file or shipped set, or a table
    naming one and the controller to take, the gains clipped to the bounds."""
    from ..model.params import ParamError
    from .gains import read_gains_file

    source = None  # which controller's gains to take: ctrl's own if the file has them, else the nested one
    label = str(ref)
    if isinstance(ref, dict):
        # { gains = FILE-or-set, from = "bsc" }: a file that holds both controllers' gains
        # (a shipped set) can still give w/FC the BSC design, through the nesting
        extra = set(ref) - {"gains", "from"}
        if extra or "gains" not in ref:
            raise SpecError(f"{where}: a start table takes 'gains' (a gains file or shipped set) and optionally "
                            f"'from' (a controller), got keys {sorted(ref)}")
        source = ref.get("from", ctrl)
        allowed = [ctrl] + ([_NESTED[ctrl]] if ctrl in _NESTED else [])
        if source not in allowed:
            raise SpecError(f"{where}.from = {source!r}: allowed {', '.join(map(repr, allowed))} "
                            f"({ctrl}'s own gains" + (f", or {_NESTED[ctrl]}'s, which {ctrl} nests)" if ctrl in _NESTED
                                                       else ")"))
        ref = ref["gains"]
        where, label = f"{where}.gains", f"{ref} ({source})"
    if not isinstance(ref, str):
        raise SpecError(f"{where}: expected a gains file path or a shipped set name, got {ref!r}")
    try:
        given = read_gains_file(ref)
    except ParamError as exc:
        raise SpecError(f"{where}: {exc}") from None
    if source is not None and source not in given:
        raise SpecError(f"{where}: '{ref}' has no {source} gains")
    if source is not None and source != ctrl:
        given = {source: given[source]}  # the nested controller's design, even where ctrl's own is there
    if ctrl in given:
        full = {**base._asdict(), **given[ctrl]}
        vals = {n: float(full[n]) for n in cfg.gains}
    elif _NESTED.get(ctrl) in given:
        b = given[_NESTED[ctrl]]
        fixed = base._asdict()
        vals = {}
        for n in cfg.gains:
            if n == "k1":
                vals[n] = b.get("k1", fixed["k1"])
            elif n in ("k2s1", "k2s2", "k3s1", "k3s2"):
                stem = n[:2]
                other = stem + ("s2" if n.endswith("s1") else "s1")
                total = b.get(stem, fixed[stem + "s1"] + fixed[stem + "s2"])
                # both parts tuned: split evenly; one tuned: it takes what the fixed one leaves
                vals[n] = total / 2 if other in cfg.gains else total - float(fixed[other])
            else:
                vals[n] = NESTED_OWN_SHARE * cfg.init[n]  # integral and adaptation: a little on (above)
    else:
        raise SpecError(f"{where}: '{ref}' has no {ctrl} gains"
                        + (f" (nor {_NESTED[ctrl]} gains, which {ctrl} nests)" if ctrl in _NESTED else ""))
    return label, {n: float(np.clip(v, *cfg.bounds[n])) for n, v in vals.items()}


def _found_plants(where: str, ref, ctrl: str) -> list[dict]:
    """The plants an ``ehss worst`` output found for ``ctrl`` ({parameter path: value} each)."""
    import pandas as pd

    if not isinstance(ref, str):
        raise SpecError(f"{where}: expected the path of an ehss worst output directory, got {ref!r}")
    d = Path(ref)
    try:
        summary = json.loads((d / "summary.json").read_text())
        found = pd.read_parquet(d / "found.parquet")
    except (OSError, ValueError):
        raise SpecError(f"{where}: '{ref}' is not an ehss worst output (summary.json and found.parquet)") from None
    from .schema import FIELD_PATHS

    paths = list(summary.get("box", {}))
    bad = [p for p in paths if p not in FIELD_PATHS]
    if bad:
        raise SpecError(f"{where}: '{ref}' varies {', '.join(bad)}, not parameter paths")
    found = found[found["controller"] == ctrl]
    if found.empty:
        raise SpecError(f"{where}: '{ref}' found no {ctrl} plants")
    return [{p: float(r[p]) for p in paths} for _, r in found.iterrows()]


def divisor_near(n: int, target: float) -> int:
    """The divisor of n closest to target (checkpoint segments and recording strides must divide the run)."""
    divs = [d for d in range(1, n + 1) if n % d == 0]
    return min(divs, key=lambda d: abs(d - target))


def tune_overrides(cfg: TuneConfig, **changes) -> TuneConfig:
    """``cfg`` with the given non-None settings replaced, checked as if the spec had set them."""
    import dataclasses

    given = {k: check(f"tune.{k}", v, schema.TUNE[k]) for k, v in changes.items() if v is not None}
    return dataclasses.replace(cfg, **given)


def load_tune(path, overrides: dict | None = None, gains_files=()) -> tuple[Spec, TuneConfig]:
    """A tune spec and its validated ``[tune]`` table.

    Args:
        gains_files: gains files or shipped set names applied over the spec's own gains (as
            for a sweep), so that the tuned controller starts from their gains. Its
            ``[tune.init]`` still wins, and default bounds (a factor of 1000 either way) are
            taken about the start. The last file that gives the controller's gains is its
            start's provenance (``TuneConfig.start_provenance``).

    Raises:
        SpecError: a bad spec, or gains files none of which gives the tuned controller's gains.
    """
    from .gains import provenance_of, read_gains_file
    from .spec import load_spec

    spec = load_spec(path, overrides, gains_files=gains_files)
    cfg = tune_config(spec)
    if gains_files:
        given = [ref for ref in gains_files if cfg.controller in read_gains_file(ref)]
        if not given:
            raise SpecError(f"--gains {', '.join(map(str, gains_files))}: no {cfg.controller} gains to start from "
                            f"(the spec tunes {cfg.controller})")
        cfg.start_provenance = {"gains_file": str(given[-1]), **provenance_of(given[-1], cfg.controller)}
    return spec, cfg


# --- batches and the loss ----------------------------------------------------------

ID_KEYS = ("variation_id", "sample_id", "scenario_index", "controller", "scenario", "map")


def make_batch(spec: Spec, seed: int, n_samples: int, corners: bool = False, plants=()):
    """(setup pytree batched over rows, sample ids, scenario ids, seed) for every plant x scenario.

    With ``corners``, the directed corners of the spec's box (:func:`accuracy.directed_corners`:
    stiff, least damped, soft, soft and sticky) join the sampled plants on every scenario,
    with sample ids after the sampled ones (their own noise). A sample of a few dozen plants
    rarely reaches the box's softest corner, where aggressive gains lose stability first;
    a design tuned without it can look best on its training plants and fail on held-out
    ones (benchmarks/RESULTS.md, issue 12). ``plants`` ({parameter path: value} each, e.g. the
    plants ``ehss worst`` found) join the same way, after the corners.
    """
    import dataclasses

    s = dataclasses.replace(spec, seed=seed, n_samples=n_samples if spec.dists else 1)
    cols = rows(s, 0, s.rows_per_controller)
    if corners or plants:
        from .accuracy import directed_corners
        from .schema import RATIO_FIELD

        over = (list(directed_corners(s).values()) if corners else []) + list(plants)
        n_scen, n_plants = len(s.scenarios), s.n_plants
        parts = [cols]
        for j, c in enumerate(over):
            for si in range(n_scen):
                r = si * n_plants  # a template row of scenario si
                one = {k: v[r:r + 1].copy() for k, v in cols.items()}
                for p, v in c.items():
                    one[p] = np.array([v])
                if RATIO_FIELD in one or RATIO_FIELD in c:  # Fs follows Fc and the ratio
                    one["friction.Fs"] = one["friction.Fc"] * one[RATIO_FIELD]
                one["sample_id"] = np.array([s.n_samples * s.n_grid + j])
                parts.append(one)
        cols = {k: np.concatenate([p[k] for p in parts]) for k in cols}
    dtype = np.float64 if spec.precision == "float64" else np.float32
    used = {k: v.astype(dtype) for k, v in cols.items() if k not in ID_KEYS}
    setup = setup_from_columns(used, spec.controllers[0])
    return setup, cols["sample_id"].astype(np.int32), cols["scenario_index"].astype(np.int32), s.seed


def tail_size(cfg: TuneConfig, n: int) -> int:
    """The runs the CVaR averages: the worst ceil((1 - alpha) n) of n (at least one)."""
    return max(1, int(math.ceil((1.0 - cfg.alpha) * n)))


def _tail_mask(r, cfg: TuneConfig):
    """The runs the CVaR averages: the worst :func:`tail_size` of them."""
    idx = jax.lax.top_k(r, tail_size(cfg, r.shape[0]))[1]
    return jnp.zeros(r.shape, bool).at[idx].set(True)


def _contributions(terms, cfg: TuneConfig, n: int, tail=None):
    """(objective, penalties) per run, each summing over the batch to its part of the loss (item 3).

    ``terms`` from :func:`make_runs` for n runs or a sub-batch of them; ``tail`` the CVaR's
    runs where the rows are a sub-batch (None: found here). Per run, so that a method can
    weigh each run's derivative (:func:`_capped_gradient`)."""
    r, over, u = terms
    if cfg.loss == "mse":
        base = r * r / n
    elif cfg.loss == "rmse":
        base = r / n
    else:
        base = jnp.where(_tail_mask(r, cfg) if tail is None else tail, r, 0.0) / tail_size(cfg, n)
    return base, (cfg.effort_weight * u * u + cfg.saturation_weight * over * over) / n


def _tail_only(cfg: TuneConfig) -> bool:
    """Whether only the CVaR's tail and the overdriven runs have a derivative in the loss."""
    return cfg.loss == "cvar" and cfg.effort_weight <= 0


def _stability_informed(cfg: TuneConfig) -> bool:
    """Whether the run's gradients are stability-informed (:func:`_stabilising`): method gradient only."""
    return cfg.stability and cfg.method == "gradient"


def _rows_with_derivative(r, over, cfg: TuneConfig, tail=None):
    """(needed, tail) per run. The CVaR averages the tail; with no effort term a run outside
    it enters the loss only through its overdrive, whose derivative is zero while its valve
    stays within the limits (relu). So the loss's gradient is that of the needed runs alone
    (:func:`tail_gradient`). Other losses need every run."""
    if not _tail_only(cfg):
        every = jnp.ones(r.shape, bool)
        return every, every
    tail = _tail_mask(r, cfg) if tail is None else tail
    return tail | ((over > 0) & (cfg.saturation_weight > 0)), tail


def make_runs(spec: Spec, cfg: TuneConfig, config: SimConfig):
    """runs(phi, batch, window=None) -> (per-run terms (3, rows), aux): the loss's per-run pieces.

    Rows of the terms: r, the RMSE plus ``chatter_weight * umax * tanh(du_rms / umax)`` [mm]
    (``diverge_penalty_mm`` for a diverged run); the
    valve overdrive log1p(relu(u_peak/umax - 1)); u_rms [V] (both 0 for a diverged run).
    The overdrive grows with the log of the command, so that thousands of volts (a loop far
    off) cannot swamp the loss, yet keeps a slope: in log-gain space its derivative is
    about 1 per decade of command, the signal that brings a saturating, chattering loop
    back (an overdrive capped at a constant, tried before, has none there). ``aux["loss"]`` is the loss they make (module docstring, item 3).
    """
    ctrl = cfg.controller

    def runs(phi, batch, window=None, stability=False, smooth=False):
        """``stability``: False (pathwise), True (stability-informed, the growth computed here) or
        a precomputed ``(growth, J)`` from :func:`make_direction` for these rows."""
        setup, sids, cids, seed = batch
        if smooth:  # the quantiser's noise model: only ever differentiated (_smoothed)
            setup = setup._replace(sensors=quantiser_as_noise(setup.sensors))
        # phi (k,) for every run alike, or (rows, k): one copy per run, whose derivative is that run's own
        gains = setup.gains(ctrl)._replace(**{n: jnp.exp(phi[..., i]) for i, n in enumerate(cfg.gains)})
        m = evaluate(ctrl, config, (gains, setup.params, setup.scenario, setup.model), sids, cids, seed,
                     window=window).metrics
        div = m.diverged
        umax = setup.params.plant.umax
        err = m.rmse_mm
        if cfg.chatter_weight > 0:
            # linear in du_rms up to a few volts (tanh(0.3) = 0.29), at most umax: a linear term let the
            # nominal BSC start's kilovolt commands set a 247 mm loss, and the gradient followed it to k1 = 12
            err = err + cfg.chatter_weight * umax * jnp.tanh(m.du_rms / umax)
        r = jnp.where(div, cfg.diverge_penalty_mm, err)
        over = jnp.where(div, 0.0, jnp.log1p(jax.nn.relu(m.u_peak / umax - 1.0)))
        u = jnp.where(div, 0.0, m.u_rms)
        growth = None
        if stability is not False:
            direction = None if stability is True else stability
            r, over, growth = _stabilising(phi, cfg, setup, config, (r, over), direction)
        tail = _tail_mask(r, cfg) if cfg.loss == "cvar" else None  # once, for the loss and the plan
        base, pen = _contributions((r, over, u), cfg, r.shape[0], tail)
        needed, tail = _rows_with_derivative(r, over, cfg, tail)
        aux = {"loss": jnp.sum(base) + jnp.sum(pen), "objective": jnp.sum(base), "n_diverged": jnp.sum(div),
               "median_rmse_mm": jnp.nanmedian(jnp.where(div, jnp.nan, m.rmse_mm)),
               "rows": {"needed": needed, "tail": tail}}  # per run (the tail gradient's plan)
        if growth is not None:
            aux["n_unstable"] = jnp.sum(_unstable(growth, cfg, config))
        return jnp.stack([r, over, u]), aux

    return runs


def _growth_direction(phi, cfg, setup, config):
    """(growth, J) per run: the frozen linearised loop's growth rate (:func:`ehss_jax.stability.loop_growth`)
    and its derivative in the tuned log gains ``phi`` (k,), both carrying no derivative.

    Per gain a tangent in forward mode; with many gains (reverse mode) one reverse pass per
    run costs less."""
    from .. import stability

    ctrl = cfg.controller
    b = (setup.gains(ctrl), setup.params, setup.scenario, setup.model)
    axes = jax.tree_util.tree_map(lambda x: 0 if jnp.ndim(x) else None, b)

    def one(ph, g, p, s, mo):
        g = g._replace(**{n: jnp.exp(ph[i]) for i, n in enumerate(cfg.gains)})
        return stability.loop_growth(ctrl, g, p, s, mo, config)

    def growth(ph):
        return jax.vmap(one, in_axes=(None, *axes))(ph, *b)

    ph0 = jax.lax.stop_gradient(phi)
    if cfg.mode == "forward":
        gr, J = jax.vmap(lambda t: jax.jvp(growth, (ph0,), (t,)), out_axes=(None, 1))(
            jnp.eye(ph0.shape[0], dtype=ph0.dtype))
    else:
        gr, J = jax.vmap(jax.value_and_grad(one), in_axes=(None, *axes))(ph0, *b)
    return jax.lax.stop_gradient(gr), jax.lax.stop_gradient(J)


def make_direction(spec: Spec, cfg: TuneConfig, config: SimConfig):
    """``(phi, batch) -> (growth, J)``: :func:`_growth_direction` of a batch's runs, as its own program.

    Why a program of its own: the gradient program then takes the direction as an input,
    so one compiled gradient program serves both fields of method gradient (the
    stability-informed one, and the plain pathwise one, given a growth of 0, which marks
    no run unstable). Compiling the analysis inline gave each field a gradient program of
    its own, and the reverse-mode w/FC programs take about a minute each to compile
    (benchmarks/RESULTS.md, session 30). The direction is the same either way.
    """
    def direction(phi, batch):
        setup = batch[0]
        if _smoothed(cfg):  # the setup the gradient program's runs see (make_runs, smooth)
            setup = setup._replace(sensors=quantiser_as_noise(setup.sensors))
        return _growth_direction(jnp.asarray(phi), cfg, setup, config)
    return direction


def no_direction(n: int, k: int, dtype):
    """A ``(growth, J)`` that marks none of n runs unstable: the plain pathwise field."""
    return jnp.zeros(n, dtype), jnp.zeros((n, k), dtype)


def field_gradient(grad, direction, informed: bool, k: int, dtype):
    """``(phi, batch, *args) -> grad(phi, batch, *args, d)``: one field of method gradient over
    the gradient program ``grad`` that both fields share, with ``d`` the stability analysis'
    output ``direction(phi, batch)`` where ``informed``, else :func:`no_direction`."""
    def g(phi, batch, *args):
        d = direction(phi, batch) if informed else no_direction(batch[1].shape[0], k, dtype)
        return grad(phi, batch, *args, d)
    return g


def _unstable(growth, cfg: TuneConfig, config: SimConfig):
    """Which runs the informed field counts as unstable: growth x duration above ``tune.unstable_efolds``."""
    return growth > cfg.unstable_efolds / config.duration


def _stabilising(phi, cfg, setup, config, terms, direction=None):
    """The per-run terms with an unstable run's derivative replaced by its stabilising direction.

    A run whose frozen linearised loop grows (:func:`ehss_jax.stability.loop_growth` above
    ``unstable_efolds``/duration: by that many e-folds or more over the run; 1 by default) limit-cycles or chatters against the valve; its
    pathwise derivative is that of a chaotic time average and points nowhere useful, while
    its error is set by the instability (benchmarks/RESULTS.md, issue 12). For such a run each term T keeps its
    value and takes the derivative ``T * d(growth)/|d(growth)|``: per log unit of gains
    along the direction that most reduces the growth, the term is credited with its own
    size. Stable runs keep their (windowed) pathwise derivatives. Values are unchanged,
    so the loss the line search accepts steps on is the true one.

    ``direction``: the runs' ``(growth, J)`` (:func:`make_direction`), or None to compute it here.
    """
    # the direction of each run's growth, normalised per run (held: only its sign and the
    # growth's own derivative matter). The growth is evaluated once: the outer derivative
    # needs only J, so it enters as a term linear in phi.
    ph0 = jax.lax.stop_gradient(phi if phi.ndim == 1 else phi[0])  # per-run copies (make_runs) are equal
    gr, J = _growth_direction(ph0, cfg, setup, config) if direction is None else direction
    norm = jnp.sqrt(jnp.sum(J * J, axis=1)) + jnp.finfo(J.dtype).tiny
    # a growth below 1/duration amplifies less than e-fold over the run, so it cannot be what sets
    # the run's error (and a neutral mode, e.g. LuGre's memory at rest, measures about 0).
    # tune.unstable_efolds raises the bar: to set the error an instability must amplify the
    # sensors' um-level noise to the run's 0.1-mm-level error, about e^5 over the run
    unstable = _unstable(gr, cfg, config)
    step = jnp.sum(J * (phi - ph0), axis=-1) / norm  # value 0; derivative: the unit direction J/|J|
    out = tuple(jnp.where(unstable, jax.lax.stop_gradient(T) * (1.0 + step), T) for T in terms)
    return (*out, gr)


def make_loss(spec: Spec, cfg: TuneConfig, config: SimConfig, stability: bool = False):
    """loss(phi, batch, window=None) -> (loss, aux): phi are the log tuned gains, batch from
    :func:`make_batch`, window an optional sensitivity window in samples (``simulate``).
    With ``stability`` the value is the same and the derivative is stability-informed
    (:func:`_stabilising`)."""
    runs = make_runs(spec, cfg, config)

    def loss(phi, batch, window=None):
        _, aux = runs(phi, batch, window, stability)
        return aux["loss"], aux

    return loss


def make_step(loss, cfg: TuneConfig, opt):
    """One optimisation step: gradient (forward or reverse mode), clip + optimiser, projection."""
    lo = jnp.log(jnp.array([cfg.bounds[n][0] for n in cfg.gains]))
    hi = jnp.log(jnp.array([cfg.bounds[n][1] for n in cfg.gains]))

    def grad_fn(phi, batch):
        if cfg.mode == "forward":
            g, aux = jax.jacfwd(loss, has_aux=True)(phi, batch)
        else:
            g, aux = jax.grad(loss, has_aux=True)(phi, batch)
        # Sensitivities of a loop near instability grow exponentially with the horizon and can
        # overflow (float32 first); such entries carry no usable direction and are dropped.
        finite = jnp.isfinite(g)
        return jnp.where(finite, g, 0.0), {**aux, "grad_nonfinite": jnp.sum(~finite)}

    def step(phi, opt_state, batch):
        g, aux = grad_fn(phi, batch)
        updates, opt_state = opt.update(g, opt_state, phi)
        phi = jnp.clip(optax.apply_updates(phi, updates), lo.astype(phi.dtype), hi.astype(phi.dtype))
        aux = {**aux, "grad_norm": optax.tree.norm(g)}
        return phi, opt_state, aux

    return step


def make_optimizer(cfg: TuneConfig):
    if cfg.schedule == "constant":
        lr = cfg.learning_rate
    elif cfg.schedule == "cosine":
        lr = optax.cosine_decay_schedule(cfg.learning_rate, cfg.steps, alpha=0.05)
    else:
        lr = optax.exponential_decay(cfg.learning_rate, cfg.steps, 0.05)
    core = optax.adam(lr) if cfg.optimizer == "adam" else optax.sgd(lr)
    return optax.chain(optax.clip_by_global_norm(cfg.clip), core), lr


def _memory(compiled) -> int | None:
    try:
        ma = compiled.memory_analysis()
        return int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
    except Exception:  # not every backend reports it
        return None


def _smoothed(cfg: TuneConfig) -> bool:
    """Whether the gradient is that of the quantiser's noise model (``tune.quantiser = "noise"``,
    :func:`ehss_jax.model.sensors.quantiser_as_noise`): method gradient only. Its value is
    never used; the loss the method accepts steps on is the quantised loop's."""
    return cfg.method == "gradient" and cfg.quantiser == "noise"


def _cap(cfg: TuneConfig) -> float:
    """The cap on each run's derivative (:func:`_capped_gradient`): method gradient only; 0: none."""
    return cfg.log_sensitivity_cap if cfg.method == "gradient" else 0.0


def _contributions_of(runs, cfg: TuneConfig, stability: bool, n: int, batch, window, tail=None):
    """``phi -> per-run contributions`` (:func:`_contributions`) of ``batch``, the function the
    gradient programs differentiate: stability-informed as asked, of the quantiser's noise model
    with ``tune.quantiser = "noise"``."""
    def contrib(phi):
        base, pen = _contributions(runs(phi, batch, window, stability, _smoothed(cfg))[0], cfg, n, tail)
        return base + pen
    return contrib


def _capped_gradient(contrib, phi, n_rows: int, cfg: TuneConfig, cap: float):
    """(loss, gradient) of ``sum(contrib(phi))``, each run's derivative capped at ``cap`` times its value.

    ``contrib(phi)`` returns per-run contributions that sum to the loss; with phi of shape
    (rows, k) each run reads its own copy. A run whose derivative exceeds ``cap`` times its
    contribution per log unit of gains claims that its error changes by a factor of e^cap
    per log unit. That is not a slope the loss has at any step a method takes: the 1 um
    quantiser and stiff bristles make a run's error rough on a scale of 1e-5 log units, and
    the pathwise derivative measures that roughness. At robust_wfc's stalled gradient
    incumbent (session 16) the tail runs' ratios were at most 15, except two at 140 to 4000
    (one: |grad| 100 on an error of 0.29 mm, finite differences -1.5 at a step of 1e-3). That
    one run set the batch's direction, and the true loss rose along it; capped anywhere from
    5 to 50 the loss fell by 6 % within 0.2 log units. A cap of 10 also cut steep runs that
    were right: on robust_bsc the method then stalled at a training loss of 1.22 against 0.96
    (benchmarks/RESULTS.md, session 17); hence 50 by default. A capped run keeps its
    direction, scaled to the cap; every other run's derivative is its own. ``cap`` 0: the
    plain sum.

    Per-run derivatives cost what the batch's does: in reverse mode each run's copy of phi
    gets its own cotangent from the one adjoint sweep (measured: the same time as a shared
    phi); in forward mode each tangent already carries every run's derivative.
    """
    if cfg.mode == "forward":
        k = phi.shape[0]
        v, G = jax.vmap(lambda t: jax.jvp(contrib, (phi,), (t,)), out_axes=(None, 1))(jnp.eye(k, dtype=phi.dtype))
    else:
        v, pull = jax.vjp(contrib, jnp.broadcast_to(phi, (n_rows, phi.shape[0])))
        G = pull(jnp.ones_like(v))[0]
    G = jnp.where(jnp.isfinite(G), G, 0.0)
    if cap > 0:
        norm = jnp.sqrt(jnp.sum(G * G, axis=1))
        G = G * jnp.minimum(1.0, cap * jnp.abs(v) / jnp.maximum(norm, jnp.finfo(G.dtype).tiny))[:, None]
    return jnp.sum(v), jnp.sum(G, axis=0)


def _grad_fn(spec: Spec, cfg: TuneConfig, config: SimConfig, stability: bool | None = None):
    """(phi, batch, window, direction=None) -> (loss, gradient), forward or reverse mode;
    stability-informed for method gradient with ``cfg.stability`` (``stability`` True/False:
    regardless), and each run's derivative capped with ``cfg.log_sensitivity_cap``
    (:func:`_capped_gradient`). A ``direction`` (:func:`make_direction`, or
    :func:`no_direction` for the pathwise field) replaces the analysis made inline."""
    stability = _stability_informed(cfg) if stability is None else stability
    runs = make_runs(spec, cfg, config)

    def fg(phi, batch, window, direction=None):
        n = batch[1].shape[0]
        how = stability if direction is None else direction
        v, g = _capped_gradient(_contributions_of(runs, cfg, how, n, batch, window), phi, n, cfg, _cap(cfg))
        if _smoothed(cfg):  # the value is the quantised loop's
            v = runs(phi, batch)[1]["loss"]
        return v, g
    return fg


def _gather(batch, idx):
    """The rows ``idx`` of a batch from :func:`make_batch` (each row's noise is keyed by its
    own ids, so a row computes the same in any sub-batch)."""
    setup, sids, cids, seed = batch
    sub = jax.tree_util.tree_map(lambda x: x[idx] if np.ndim(x) else x, setup)
    return sub, sids[idx], cids[idx], seed


def tail_gradient(spec: Spec, cfg: TuneConfig, config: SimConfig, n: int, stability: bool | None = None):
    """``(m, fg)``: the loss's gradient from a sub-batch of m of the n training runs, or None.

    With the CVaR and no effort term only the tail and the overdriven runs have a
    derivative in the loss (:func:`_rows_with_derivative`; the CVaR's derivative is the
    mean of its tail runs' derivatives). ``fg(phi, sub, tail, window, keep=None,
    direction=None)`` differentiates the part of the loss that a sub-batch carries,
    ``sum(r[tail]) / k + saturation_weight * sum(over^2) / n``, each row's share weighted by
    ``keep`` (1 or 0; None: all 1): the whole batch's gradient when ``sub`` holds every needed
    run, the other rows padding with no derivative (:func:`plan_rows`). m is fixed (the tail
    plus an eighth of the batch for overdriven runs), so one program serves every step; a step
    whose needed runs do not fit sums the gradients of several sub-batches, each needed run
    kept in one of them (:func:`plan_chunks`), so that no whole-batch program is compiled.
    Half the runs of an alpha = 0.5 CVaR: about 0.6 of the price. Stability-informed and
    capped as :func:`_grad_fn`, with ``direction`` as there.
    """
    if not _tail_only(cfg):
        return None
    k = tail_size(cfg, n)
    m = min(n, k + math.ceil(n / 8))
    if m >= n:
        return None
    runs = make_runs(spec, cfg, config)
    stability = _stability_informed(cfg) if stability is None else stability

    def fg(phi, sub, tail, window, keep=None, direction=None):
        share = _contributions_of(runs, cfg, stability if direction is None else direction, n, sub, window, tail)
        contrib = share if keep is None else (lambda ph: share(ph) * keep)
        return _capped_gradient(contrib, phi, m, cfg, _cap(cfg))[1]
    return m, fg


def plan_rows(needed, m: int):
    """Sorted indices of an m-row sub-batch holding every needed run, padded with the first
    others; None when the needed runs do not fit."""
    needed = np.asarray(needed, bool)
    idx = np.flatnonzero(needed)
    if len(idx) > m:
        return None
    return np.sort(np.concatenate([idx, np.flatnonzero(~needed)[:m - len(idx)]]))


def plan_chunks(needed, m: int):
    """``[(idx, keep)]``: m-row sub-batches whose gradients sum to the whole batch's.

    Every needed run is kept (``keep`` 1) in exactly one of them; the rest of each is padding
    (``keep`` 0): first runs with no derivative, then, where those run out, needed runs that
    another sub-batch keeps. One sub-batch when the needed runs fit (:func:`plan_rows`'s rows).
    """
    needed = np.asarray(needed, bool)
    n = len(needed)
    own = np.flatnonzero(needed)
    parts = [own[i:i + m] for i in range(0, len(own), m)] or [own]
    out = []
    for part in parts:
        mine = np.zeros(n, bool)
        mine[part] = True
        pad = np.concatenate([np.flatnonzero(~needed), np.flatnonzero(needed & ~mine)])[:m - len(part)]
        idx = np.concatenate([part, pad])
        order = np.argsort(idx, kind="stable")
        out.append((idx[order], mine[idx][order].astype(np.float64)))
    return out


GRAD_COST_REPEATS = 3


def _price_ratio(slow, fast, repeats: int = GRAD_COST_REPEATS) -> float:
    """Wall time of ``slow()`` over that of ``fast()``: each once untimed, then the fastest of
    ``repeats`` alternating timings of each (the minimum is the least disturbed by other work)."""
    slow(), fast()
    ts, tf = [], []
    for _ in range(repeats):
        t = time.perf_counter(); fast(); tf.append(time.perf_counter() - t)
        t = time.perf_counter(); slow(); ts.append(time.perf_counter() - t)
    return min(ts) / max(min(tf), 1e-9)


def nominal_grad_cost(cfg: TuneConfig, informed: bool | None = None) -> float:
    """Forward-pass equivalents charged per gradient: 1 + one per tangent in forward mode;
    in reverse mode the checkpointed forward, its recomputation and the adjoint sweep (about
    two forward passes) make 4; the stability analysis of method gradient (``cfg.stability``;
    ``informed`` True/False: regardless) is charged one more. ``run_tune`` also measures the
    ratio and reports both."""
    base = 1.0 + len(cfg.gains) if cfg.mode == "forward" else 4.0
    return base + (1.0 if (_stability_informed(cfg) if informed is None else informed) else 0.0)


def _pathwise_fallback(cfg: TuneConfig) -> bool:
    """Whether method gradient has the plain pathwise gradient as its second field."""
    return _stability_informed(cfg) and cfg.pathwise_fallback


def _accuracy_after(spec: Spec, ctrl: str, gains, log=None) -> dict | None:
    """The accuracy check again, at the tuned gains and the run's substep count (auto only).

    ``spec`` is the resolved spec the run used. The count was certified on probes at the
    start gains, whose loops may oscillate where the tuned ones are damped, or be softer
    than a tuned design that is stiffer; so the tuned design's certificate is its own.
    Returns the check's record less its probes, or None when the spec gave its count.
    """
    if spec.substeps != "auto":
        return None
    import dataclasses

    from . import accuracy

    n = spec.substeps_for(ctrl)
    tuned = dataclasses.replace(spec, gains={**spec.gains, ctrl: gains})
    rec = accuracy.choose_substeps(tuned, candidates=(n,), max_substeps=n)
    rec = {k: v for k, v in rec.items() if k != "probes"}
    if log:
        dev = rec["max_dev_um"][ctrl]  # None: a probe's deviation is not finite
        log(f"accuracy check at the tuned gains: {ctrl} at {n} substeps, largest deviation "
            + (f"{dev:.3g} um " if dev is not None else "not finite ")
            + ("(certified on the probes" + (
                f"; {v['beyond_tolerance']} of {v['well_conditioned']} held-out design rows beyond it)"
                if (v := (rec.get("held_out") or {}).get(ctrl)) else ")") if rec["certified"] else
               f"above the {rec['tolerance_um']:g} um tolerance: the tuned design's losses are not certified "
               "at this count (an explicit, larger substeps in the spec runs it finer)"))
    return rec


def _compile_together(getters):
    """Call each lazy compile of ``getters`` at once, one thread each, up to the cores this
    process may use: XLA compiles a program on about one core, and the GIL is released while
    it does (tracing still takes turns)."""
    from concurrent.futures import ThreadPoolExecutor

    cores = usable_cores()
    if cores < 2 or len(getters) < 2:
        for g in getters:
            g()
        return
    with ThreadPoolExecutor(max_workers=min(cores, len(getters))) as pool:
        for f in [pool.submit(g) for g in getters]:
            f.result()


def run_tune(spec: Spec, cfg: TuneConfig, out_dir: Path | None = None, log=print, quiet: bool = False) -> dict:
    """Tune with ``cfg.method``, keep the best training incumbent, validate it on held-out plants;
    write gains.json, history.parquet and summary.json to ``out_dir``.

    Every method runs on the same :class:`optimisers.Problem`: the same training batch, loss,
    bounds and budget (``budget_s`` of wall time after compilation and/or ``max_evals``
    training-batch evaluations). The incumbent is validated every tenth of the budget, and
    the returned gains are the best on the training batch (validation only measures them).
    """
    import pandas as pd

    from . import optimisers

    out_dir = Path(out_dir) if out_dir else Path("results") / "tune" / spec.name
    check = None
    if spec.substeps == "auto":  # the accuracy check over the training box, before any gradient
        from . import accuracy

        check = accuracy.choose_substeps(spec, log=None if quiet else log)
        spec = accuracy.resolved(spec, check["substeps"])
    gradient_based = cfg.method in ("gradient", "adam")
    config = spec.config()._replace(checkpoint_every=cfg.checkpoint_every if cfg.mode == "reverse" else 0)
    dtype = np.float64 if spec.precision == "float64" else np.float32
    train = make_batch(spec, spec.seed, spec.n_samples, corners=cfg.corners, plants=cfg.plants)
    val = make_batch(spec, spec.seed + 1_000_003, cfg.validation_n, corners=cfg.validation_corners)
    n_train, n_val = len(train[1]), len(val[1])
    f_loss = make_loss(spec, cfg, spec.config())
    phi0 = np.log([cfg.init[n] for n in cfg.gains])

    t0 = time.perf_counter()
    grad_cost_measured, compile_s = None, 0.0
    n_steps = spec.n_steps
    problem = None

    def later(fn, *example):
        """``fn`` compiled on first need, outside the method's budget like every compile."""
        box = []

        def get():
            nonlocal compile_s
            if not box:
                t = time.perf_counter()
                box.append(fn.lower(*example).compile())
                dt = time.perf_counter() - t
                compile_s += dt
                if problem is not None:
                    problem.t0 += dt
            return box[0]
        return get

    fwd_train = later(jax.jit(f_loss), jnp.asarray(phi0, dtype), train)
    fwd_val = later(jax.jit(f_loss), jnp.asarray(phi0, dtype), val)
    many = None
    if cfg.batch_trials and cfg.method in ("gradient", "cmaes"):
        # the line search's likely trials in one pass (optimisers.Problem.prefetch): the same
        # loss on TRIALS copies of the batch, one point each
        many = later(jax.jit(jax.vmap(f_loss, in_axes=(0, None))),
                     jnp.zeros((optimisers.TRIALS, len(phi0)), dtype), train)

    # method gradient with a CVaR: each gradient from the runs that have a derivative
    # (tail_gradient), planned from the forward pass at the same point, which the method
    # always evaluates first; a step whose needed runs do not fit sums several sub-batches'
    # gradients (plan_chunks). With the pathwise fallback a second field (alt): the plain
    # gradient. One gradient program serves both fields: the stability analysis is a program
    # of its own (make_direction) whose output the informed field passes in, and the pathwise
    # field passes no_direction.
    fields = ([False, True] if _pathwise_fallback(cfg) else [False]) if gradient_based else []
    informed_of = {False: _stability_informed(cfg), True: False}
    any_informed = any(informed_of[a] for a in fields)
    tail = tail_gradient(spec, cfg, config, n_train, False) if cfg.method == "gradient" else None
    m_rows, sub0, grad_prog, dir_prog = None, None, None, None
    k_gains = len(phi0)
    if gradient_based:
        if tail is not None:
            m_rows = tail[0]
            sub0 = (_gather(train, np.arange(m_rows)), jnp.zeros(m_rows, bool))  # a sub-batch of the program's shape
            shape_batch, rows = sub0[0], m_rows
            example = (jnp.asarray(phi0, dtype), *sub0, jnp.int32(n_steps), jnp.ones(m_rows, dtype))
            fn = tail[1]
        else:
            shape_batch, rows = train, n_train
            example = (jnp.asarray(phi0, dtype), train, jnp.int32(n_steps))
            fn = _grad_fn(spec, cfg, config, False)
        if any_informed:
            dir_prog = later(jax.jit(make_direction(spec, cfg, config)), jnp.asarray(phi0, dtype), shape_batch)
            grad_prog = later(jax.jit(fn), *example, no_direction(rows, k_gains, dtype))
        else:
            grad_prog = later(jax.jit(fn), *example)
    # every program compiled now, side by side: XLA compiles one program on about one core
    # (a tune_wfc run used 1.2 cores while it compiled), and the gradient program alone takes
    # about a minute (benchmarks/RESULTS.md, session 30)
    _compile_together([g for g in (grad_prog, dir_prog, fwd_train, fwd_val, many) if g is not None])
    compile_s = time.perf_counter() - t0
    fwd_train_c, fwd_val_c = fwd_train(), fwd_val()
    mem = {"step_bytes": max(_memory(grad_prog()) or 0, _memory(dir_prog()) or 0) if dir_prog else
           (_memory(grad_prog()) if gradient_based else None), "forward_bytes": _memory(fwd_train_c)}
    def key(phi):  # a point's key in the caches below: its float64 bytes
        return np.asarray(phi, float).tobytes()

    seen = {}  # key -> (loss, needed runs, tail runs) of recent forward passes
    tail_stats = {"gradients_from_tail": 0, "gradients_whole_batch": 0}
    has_tail = gradient_based and tail is not None

    def remember(phi, v, needed, tail_rows):
        if len(seen) > 64:  # as long as optimisers.Problem remembers a loss, so a gradient there plans from it
            seen.pop(next(iter(seen)))
        seen[key(phi)] = (float(v), np.asarray(needed), np.asarray(tail_rows))

    # key -> diverged training runs, for every point a forward pass evaluated: the history's
    # n_diverged (a trial that sends a tail run to the divergence penalty jumps by penalty / tail)
    diverged_at = {}

    def f_train(phi):
        v, aux = fwd_train_c(jnp.asarray(phi, dtype), train)
        diverged_at[key(phi)] = float(aux["n_diverged"])
        if has_tail:
            remember(phi, v, aux["rows"]["needed"], aux["rows"]["tail"])
        return float(v)

    f_many = None
    if many is not None:
        many_c = many()

        def f_many(phis):
            vs, aux = many_c(jnp.asarray(phis, dtype), train)
            vs = np.asarray(vs)
            for phi, nd in zip(phis, np.asarray(aux["n_diverged"])):
                diverged_at[key(phi)] = float(nd)
            if has_tail:  # one transfer per array, not one slice per point
                needed, tails = np.asarray(aux["rows"]["needed"]), np.asarray(aux["rows"]["tail"])
                for i, phi in enumerate(phis):
                    remember(phi, vs[i], needed[i], tails[i])
            return [float(v) for v in vs]

    def plan(phi):
        """(loss, [(idx, keep)]) from the forward pass at phi, or None where none was kept."""
        hit = seen.get(key(phi)) if has_tail else None
        return (hit[0], hit[2], plan_chunks(hit[1], m_rows)) if hit is not None else None

    def grad_cost_of(phi, alt=False):
        pl = plan(phi)
        if pl is None:  # a forward pass to plan from, and at worst every sub-batch
            return 1.0 + nominal_grad_cost(cfg, informed_of[alt]) * math.ceil(n_train / m_rows) * m_rows / n_train
        return nominal_grad_cost(cfg, informed_of[alt]) * len(pl[2]) * m_rows / n_train

    def gradient_of(phi, batch, alt, *args):
        """The field's gradient program on ``batch`` (the informed field: its direction first)."""
        ph = jnp.asarray(phi, dtype)
        if not any_informed:
            return grad_prog()(ph, batch, *args)
        return field_gradient(lambda *a: grad_prog()(*a), lambda *a: dir_prog()(*a), informed_of[alt], k_gains,
                              dtype)(ph, batch, *args)

    def field(alt):
        def fg_train(phi, window):
            w = jnp.int32(n_steps if window is None else window)
            if not has_tail:
                v, g = gradient_of(phi, train, alt, w)
                tail_stats["gradients_whole_batch"] += 1
                return float(v), np.asarray(g)
            pl = plan(phi)
            if pl is None:
                f_train(phi)  # not kept (evicted): plan from a fresh forward pass
                pl = plan(phi)
            v, tail_rows, chunks = pl
            g = 0.0
            for idx, keep in chunks:
                g = g + np.asarray(gradient_of(phi, _gather(train, idx), alt, jnp.asarray(tail_rows[idx]), w,
                                               jnp.asarray(keep, dtype)))
            tail_stats["gradients_from_tail" if len(chunks) == 1 else "gradients_whole_batch"] += 1
            return v, g
        return fg_train

    def f_val(phi):
        return float(fwd_val_c(jnp.asarray(phi, dtype), val)[0])

    def aux_of(phi, which):
        c, b = (fwd_val_c, val) if which == "val" else (fwd_train_c, train)
        return {k: float(v) for k, v in c(jnp.asarray(phi, dtype), b)[1].items() if k != "rows"}

    if gradient_based:  # the measured price of a gradient, in forward passes of the training batch
        # the price of the program the steps use (from the tail: m of the n runs). A program's
        # first execution pays one-off costs (buffers, thread pools), and one timing on a shared
        # machine varies by tens of per cent: so each program runs once untimed, then the fastest
        # of GRAD_COST_REPEATS alternating timings of each is compared.
        def fwd():
            fwd_train_c(jnp.asarray(phi0, dtype), train)[0].block_until_ready()

        def grad():  # the first field's gradient, its direction included
            args = (*sub0[1:], jnp.int32(n_steps), jnp.ones(m_rows, dtype)) if has_tail else (jnp.int32(n_steps),)
            jax.block_until_ready(gradient_of(phi0, sub0[0] if has_tail else train, False, *args))

        grad_cost_measured = _price_ratio(grad, fwd)
    start_train, start_val = aux_of(phi0, "train"), aux_of(phi0, "val")
    validations = []

    def validate(p):
        phi = p.best_phi
        if validations and np.array_equal(validations[-1]["phi"], phi):
            v = validations[-1]["val_loss"]
        else:
            v = f_val(phi)
        validations.append({"wall_s": p.elapsed, "evaluations": p.evals, "val_loss": v, "phi": phi.copy()})
        p.history[-1]["val_loss"] = v
        if not quiet:
            log(f"  {p.elapsed:6.1f} s, {p.evals:7.1f} evaluations: training {p.best_f:.4g}  validation {v:.4g}")

    lo = np.log([cfg.bounds[n][0] for n in cfg.gains])
    hi = np.log([cfg.bounds[n][1] for n in cfg.gains])
    budget_s, max_evals = cfg.budget_s, cfg.max_evals
    if cfg.method == "adam" and budget_s is None and max_evals is None:
        max_evals = cfg.steps * nominal_grad_cost(cfg) + 1
    starts = cfg.starts
    if cfg.method == "none":
        # one evaluation of the start it was given (not the best of the candidates), whatever
        # budget the spec gives the other methods
        budget_s, max_evals, starts = None, 1.0, []
    problem = optimisers.Problem(
        f=f_train, fg=field(False) if gradient_based else None, lo=lo, hi=hi, phi0=phi0, f_many=f_many,
        fg_alt=field(True) if True in fields else None,
        grad_cost=nominal_grad_cost(cfg), grad_cost_alt=nominal_grad_cost(cfg, False), runs=n_train,
        grad_cost_of=grad_cost_of if has_tail else None,
        starts=[np.log([g[n] for n in cfg.gains]) for _, g in starts],
        budget_s=budget_s, max_evals=max_evals, on_checkpoint=validate,
        checkpoint_every_s=budget_s / 10 if budget_s else None,
        checkpoint_every_evals=max_evals / 10 if max_evals else None)
    settings = {"horizon_samples": n_steps, "window0_samples": max(1, round(cfg.window_s * spec.rate)),
                "sign_step": cfg.sign_step, "expand": cfg.expand, "steps": cfg.steps,
                "optax": make_optimizer(cfg)[0]}
    log(f"tune {cfg.controller} ({', '.join(cfg.gains)}) by {cfg.method}: {n_train} training and {n_val} "
        f"validation runs, start loss {start_train['loss']:.4g} (validation {start_val['loss']:.4g}); budget "
        + " / ".join(x for x in (f"{budget_s:g} s" if budget_s else "", f"{max_evals:g} evaluations"
                                 if max_evals else "") if x))
    stopped = optimisers.run(cfg.method, problem, spec.seed, settings)
    wall = problem.elapsed
    start_labels = ["init"] + [label for label, _ in starts]
    started = {"start": start_labels[problem.start_index], "start_losses": dict(zip(start_labels, problem.start_losses))}
    if problem.best_phi is None or not np.isfinite(problem.best_f):
        problem.best_phi, problem.best_f = phi0, start_train["loss"]
    best_phi = problem.best_phi
    if not validations or not np.array_equal(validations[-1]["phi"], best_phi):
        validations.append({"wall_s": wall, "evaluations": problem.evals, "val_loss": f_val(best_phi),
                            "phi": best_phi.copy()})
        if problem.history:
            problem.history[-1]["val_loss"] = validations[-1]["val_loss"]
    end_train = aux_of(best_phi, "train")
    end_val = validations[-1]["val_loss"]
    # the start itself where nothing beat it (method none, or a method that never improved):
    # exp(log(g)) can differ from g in its last bit, and a scored design must come back as given
    tuned = ({n: float(cfg.init[n]) for n in cfg.gains} if np.array_equal(best_phi, phi0) else
             {n: float(np.exp(best_phi[i])) for i, n in enumerate(cfg.gains)})
    gains = spec.gains[cfg.controller]._replace(**tuned)
    history = [{"step": 0, "kind": "start", "wall_s": 0.0, "evaluations": 0.0, "closed_loops": 0.0,
                "train_loss": start_train["loss"], "best_train_loss": start_train["loss"],
                "val_loss": start_val["loss"], "window": -1, "grad_norm": math.nan,
                "n_diverged": start_train["n_diverged"], **{f"gain.{n}": cfg.init[n] for n in cfg.gains}}]
    for i, h in enumerate(problem.history, 1):
        row = {k: v for k, v in h.items() if k != "phi"}
        history.append({"step": i, "val_loss": math.nan,
                        "n_diverged": diverged_at.get(key(h["phi"]), math.nan), **row,
                        **{f"gain.{n}": float(np.exp(h["phi"][j])) for j, n in enumerate(cfg.gains)}})
    best_step = next((r["step"] for r in history if r["train_loss"] == problem.best_f), 0)
    after = _accuracy_after(spec, cfg.controller, gains, log=None if quiet else log)
    spent_loops = problem.evals * n_train + n_val * (len(validations) + 1)
    summary = {
        "controller": cfg.controller, "spec": spec.name, "seed": spec.seed, "tuned": cfg.gains, "loss": cfg.loss,
        "method": cfg.method,
        "mode": cfg.mode if gradient_based else None, "stopped": stopped, "batch_trials": f_many is not None,
        "batched_forward_passes": problem.n_batched,
        "budget_s": budget_s, "max_evals": max_evals,
        "loss_before": start_train["loss"], "loss_after": end_train["loss"],
        "validation_before": start_val["loss"], "validation_after": end_val, "best_step": best_step,
        "steps_run": len(problem.history), "evaluations": problem.evals, "forward_passes": problem.n_forward,
        "gradients": problem.n_gradient, "grad_cost_nominal": problem.grad_cost if gradient_based else None,
        "gradient_rows": m_rows if has_tail else (n_train if gradient_based else None),
        **(tail_stats if has_tail else {}),
        **({"gradients_pathwise": problem.n_gradient_alt} if True in fields else {}),
        # what the budget charges for the program grad_cost_measured times: set them side by side
        # (w/FC's reverse-mode tail gradient on robust_wfc costs about 2.4 times its charge)
        "grad_cost_measured": grad_cost_measured,
        "grad_cost_charged": (nominal_grad_cost(cfg) * (m_rows / n_train if has_tail else 1.0)
                              if gradient_based else None),
        "closed_loops_spent": spent_loops,
        "variations_spent": int(round(spent_loops)),
        "wall_s": wall, "compile_s": compile_s, "peak_bytes_step": mem["step_bytes"],
        "peak_bytes_forward": mem["forward_bytes"], "gains_before": {n: cfg.init[n] for n in cfg.gains},
        "gains_after": tuned, "spec_hash": spec.hash, "ehss_jax": __version__, "jax": jax.__version__,
        "engine_revision": ENGINE_REVISION,
        "date": datetime.date.today().isoformat(), "train_runs": n_train, "validation_runs": n_val,
        "validations": [{k: v for k, v in r.items() if k != "phi"} for r in validations],
        "n_diverged_after": end_train["n_diverged"], "substeps": spec.run_substeps, **started,
        **({"accuracy": {k: v for k, v in check.items() if k != "probes"}} if check else {}),
        **({"accuracy_after": after} if after else {}),
        **({"start_provenance": cfg.start_provenance} if cfg.start_provenance else {}),
    }
    log(f"  {cfg.method} stopped ({stopped}) after {wall:.1f} s: training {summary['loss_after']:.4g}, "
        f"validation {end_val:.4g}")
    if grad_cost_measured is not None:
        log(f"  a gradient cost {grad_cost_measured:.2f} forward passes of the training batch in time; "
            f"the evaluation budget charges {summary['grad_cost_charged']:.2f}")
    out_dir.mkdir(parents=True, exist_ok=True)
    from ..model.params import Setup
    from .table import write_parquet

    write_gains_file(out_dir / "gains.json", Setup()._replace(**{cfg.controller: gains}), [cfg.controller],
                     {"procedure": f"ehss tune {spec.name} --method {cfg.method}"
                      + (f" --gains {cfg.start_provenance['gains_file']}" if cfg.start_provenance else "")
                      + (f" --budget-s {budget_s:g}" if budget_s else "")
                      + (f" --max-evals {max_evals:g}" if max_evals and cfg.method != "none" else ""), **summary})
    write_parquet(pd.DataFrame(history), out_dir / "history.parquet",
                  {"kind": "tune_history", "spec": spec.text, **summary})
    atomic_write_bytes(out_dir / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    summary["out_dir"] = str(out_dir)
    return summary
