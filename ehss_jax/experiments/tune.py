"""Gradient tuning of controller gains through the whole closed loop, robustly over a batch of plants.

A tune spec is a sweep spec (plants, scenarios, sensors, horizon) for exactly one
controller plus a ``[tune]`` table: which gains to tune, their bounds, the loss, the
optimiser and its budget. The procedure:

1. Training batch: the spec's plant variations x scenarios (``spec.rows``); validation
   batch: the same design with another seed (different plants and noise).
2. Parameters: the tuned gains in log space, ``gain = exp(phi)``, projected onto
   ``[log lo, log hi]`` after every step (positive gains, bounds respected).
3. Loss over the batch of per-run RMSE r_i [mm] (a diverged run counts as
   ``diverge_penalty_mm``): ``mse`` mean of r^2, ``rmse`` mean of r, or ``cvar`` the mean
   of the worst (1 - alpha) share (robust design); plus optional penalties
   ``effort_weight * mean(u_rms^2)`` and ``saturation_weight * mean(relu(u_peak/umax - 1)^2)``.
4. Gradient: forward mode (``jax.jacfwd``, one tangent per tuned gain; memory flat in the
   horizon; a diverged run's tangents are discarded by the ``where`` that penalises it)
   or reverse mode (``jax.grad`` through a ``jax.checkpoint``-ed scan, non-finite entries
   zeroed). Quantisation passes gradients straight through; |x2| and square roots are
   smooth or guarded in the model itself.
5. optax: global-norm clipping, then Adam (or SGD) on a learning-rate schedule.
6. Validation every ``eval_every`` steps; the best-validation gains are kept; stop after
   ``patience`` steps without a validation improvement.

References:
    optax documentation (chain, clip_by_global_norm, adam, schedules).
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

from .._version import __version__
from .gains import write_gains_file
from ..model.params import FIELDS, GAINS_TYPES, SimConfig, suggest
from ..simulate import evaluate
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
    optimizer: str = "adam"
    learning_rate: float = 0.05
    schedule: str = "cosine"
    steps: int = 100
    clip: float = 1.0
    validation_n: int = 16
    eval_every: int = 5
    patience: int = 40
    mode: str = "forward"
    checkpoint_every: int = 0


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
        if k not in ("gains", "init", "bounds"):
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
    n_steps = spec.n_steps
    if cfg.mode == "reverse":
        if cfg.checkpoint_every == 0:
            cfg.checkpoint_every = _divisor_near(n_steps, math.sqrt(n_steps))
        elif n_steps % cfg.checkpoint_every:
            raise SpecError(f"tune.checkpoint_every = {cfg.checkpoint_every} must divide the {n_steps} samples")
    return cfg


def _divisor_near(n: int, target: float) -> int:
    divs = [d for d in range(1, n + 1) if n % d == 0]
    return min(divs, key=lambda d: abs(d - target))


def load_tune(path, overrides: dict | None = None) -> tuple[Spec, TuneConfig]:
    from .spec import load_spec

    spec = load_spec(path, overrides)
    return spec, tune_config(spec)


# --- batches and the loss ----------------------------------------------------------

ID_KEYS = ("variation_id", "sample_id", "scenario_index", "controller", "scenario", "map")


def make_batch(spec: Spec, seed: int, n_samples: int):
    """(setup pytree batched over rows, sample ids, scenario ids) for every plant x scenario."""
    import dataclasses

    s = dataclasses.replace(spec, seed=seed, n_samples=n_samples if spec.dists else 1)
    cols = rows(s, 0, s.rows_per_controller)
    dtype = np.float64 if spec.precision == "float64" else np.float32
    used = {k: v.astype(dtype) for k, v in cols.items() if k not in ID_KEYS}
    setup = setup_from_columns(used, spec.controllers[0])
    return setup, cols["sample_id"].astype(np.int32), cols["scenario_index"].astype(np.int32), s.seed


def _aggregate(r, cfg: TuneConfig):
    if cfg.loss == "mse":
        return jnp.mean(r * r)
    if cfg.loss == "rmse":
        return jnp.mean(r)
    k = max(1, int(math.ceil((1.0 - cfg.alpha) * r.shape[0])))
    return jnp.mean(jax.lax.top_k(r, k)[0])


def make_loss(spec: Spec, cfg: TuneConfig, config: SimConfig):
    """loss(phi, batch) -> (loss, aux): phi are the log tuned gains, batch from :func:`make_batch`."""
    ctrl = cfg.controller

    def loss(phi, batch):
        setup, sids, cids, seed = batch
        gains = setup.gains(ctrl)._replace(**{n: jnp.exp(phi[i]) for i, n in enumerate(cfg.gains)})
        m = evaluate(ctrl, config, (gains, setup.params, setup.scenario, setup.model), sids, cids, seed).metrics
        div = m.diverged
        r = jnp.where(div, cfg.diverge_penalty_mm, m.rmse_mm)
        base = _aggregate(r, cfg)
        umax = setup.params.plant.umax
        effort = jnp.mean(jnp.where(div, 0.0, m.u_rms) ** 2)
        # capped, so that a command of thousands of volts (a loop far off) cannot swamp the loss
        over = jnp.mean(jnp.where(div, 0.0, jnp.minimum(jax.nn.relu(m.u_peak / umax - 1.0), 10.0)) ** 2)
        total = base + cfg.effort_weight * effort + cfg.saturation_weight * over
        aux = {"loss": total, "objective": base, "n_diverged": jnp.sum(div),
               "median_rmse_mm": jnp.nanmedian(jnp.where(div, jnp.nan, m.rmse_mm))}
        return total, aux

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


def run_tune(spec: Spec, cfg: TuneConfig, out_dir: Path | None = None, log=print, quiet: bool = False) -> dict:
    """Tune, validate, keep the best; write gains.json, history.parquet and summary.json to ``out_dir``."""
    import pandas as pd

    out_dir = Path(out_dir) if out_dir else Path("results") / "tune" / spec.name
    check = None
    if spec.substeps == "auto":  # the accuracy check over the training box, before any gradient
        from . import accuracy

        check = accuracy.choose_substeps(spec, log=None if quiet else log)
        spec = accuracy.resolved(spec, check["substeps"])
    config = spec.config()._replace(checkpoint_every=cfg.checkpoint_every if cfg.mode == "reverse" else 0)
    dtype = np.float64 if spec.precision == "float64" else np.float32
    train = make_batch(spec, spec.seed, spec.n_samples)
    val = make_batch(spec, spec.seed + 1_000_003, cfg.validation_n)
    n_train, n_val = len(train[1]), len(val[1])
    loss = make_loss(spec, cfg, config)
    opt, lr = make_optimizer(cfg)
    step = make_step(loss, cfg, opt)
    phi = jnp.log(jnp.array([cfg.init[n] for n in cfg.gains], dtype=dtype))
    opt_state = opt.init(phi)

    t0 = time.perf_counter()
    step_c = jax.jit(step).lower(phi, opt_state, train).compile()
    fwd_c = jax.jit(loss).lower(phi, val).compile()
    fwd_train_c = jax.jit(loss).lower(phi, train).compile()
    compile_s = time.perf_counter() - t0
    mem = {"step_bytes": _memory(step_c), "forward_bytes": _memory(fwd_train_c)}

    def evaluate(p, which):
        return {k: float(v) for k, v in (fwd_c if which == "val" else fwd_train_c)(p, val if which == "val"
                                                                                   else train)[1].items()}

    start_train = evaluate(phi, "train")
    start_val = evaluate(phi, "val")
    best = {"val": start_val["loss"], "phi": np.asarray(phi), "step": 0}
    history = [{"step": 0, "train_loss": start_train["loss"], "val_loss": start_val["loss"],
                "grad_norm": math.nan, "grad_nonfinite": 0, "n_diverged": start_train["n_diverged"], "variations": n_train + n_val,
                "wall_s": 0.0, **{f"gain.{n}": cfg.init[n] for n in cfg.gains}}]
    spent = n_train + n_val
    t_run = time.perf_counter()
    since_best = 0
    log(f"tune {cfg.controller} ({', '.join(cfg.gains)}): {n_train} training and {n_val} validation runs, "
        f"{cfg.mode} mode, start loss {start_train['loss']:.4g} (validation {start_val['loss']:.4g})")
    stopped_early = False
    for k in range(1, cfg.steps + 1):
        phi, opt_state, aux = step_c(phi, opt_state, train)
        aux = {a: float(v) for a, v in aux.items()}
        spent += n_train
        row = {"step": k, "train_loss": aux["loss"], "val_loss": math.nan, "grad_norm": aux["grad_norm"],
               "grad_nonfinite": aux["grad_nonfinite"],
               "n_diverged": aux["n_diverged"], "variations": spent, "wall_s": time.perf_counter() - t_run,
               **{f"gain.{n}": float(np.exp(phi[i])) for i, n in enumerate(cfg.gains)}}
        since_best += 1
        if k % cfg.eval_every == 0 or k == cfg.steps:
            v = evaluate(phi, "val")
            spent += n_val
            row["val_loss"], row["variations"] = v["loss"], spent
            if v["loss"] < best["val"] and np.all(np.isfinite(np.asarray(phi))):
                best = {"val": v["loss"], "phi": np.asarray(phi), "step": k}
                since_best = 0
            if not quiet:
                log(f"  step {k:4d}: train {aux['loss']:.4g}  validation {v['loss']:.4g}  "
                    f"|grad| {aux['grad_norm']:.3g}  best {best['val']:.4g} @ {best['step']}")
        history.append(row)
        if since_best >= cfg.patience:
            stopped_early = True
            log(f"  early stop at step {k}: no validation improvement for {cfg.patience} steps")
            break
    wall = time.perf_counter() - t_run
    best_phi = jnp.asarray(best["phi"])
    end_train = evaluate(best_phi, "train")
    tuned = {n: float(np.exp(best["phi"][i])) for i, n in enumerate(cfg.gains)}
    gains = spec.gains[cfg.controller]._replace(**tuned)
    summary = {
        "controller": cfg.controller, "tuned": cfg.gains, "loss": cfg.loss, "mode": cfg.mode,
        "loss_before": start_train["loss"], "loss_after": end_train["loss"],
        "validation_before": start_val["loss"], "validation_after": best["val"], "best_step": best["step"],
        "steps_run": history[-1]["step"], "stopped_early": stopped_early, "variations_spent": spent,
        "wall_s": wall, "compile_s": compile_s, "peak_bytes_step": mem["step_bytes"],
        "peak_bytes_forward": mem["forward_bytes"], "gains_before": {n: cfg.init[n] for n in cfg.gains},
        "gains_after": tuned, "spec_hash": spec.hash, "ehss_jax": __version__, "jax": jax.__version__,
        "date": datetime.date.today().isoformat(), "train_runs": n_train, "validation_runs": n_val,
        "substeps": spec.run_substeps,
        **({"accuracy": {k: v for k, v in check.items() if k != "probes"}} if check else {}),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    from ..model.params import Setup
    from .table import write_parquet

    write_gains_file(out_dir / "gains.json", Setup()._replace(**{cfg.controller: gains}), [cfg.controller],
                     {"procedure": f"ehss tune {spec.name}", **summary})
    write_parquet(pd.DataFrame(history), out_dir / "history.parquet",
                  {"kind": "tune_history", "spec": spec.text, **summary})
    atomic_write_bytes(out_dir / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    summary["out_dir"] = str(out_dir)
    return summary
