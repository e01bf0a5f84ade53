"""Gradient tuning against the derivative-free optimisers the alternatives use, on the same problem.

Problem: a tune spec (default sweeps/tune_pid.toml): its training batch, loss and bounds.
Methods, each given the same budget of simulated closed-loop variations:
  * gradient: ehss_jax.tune (optax Adam on forward-mode gradients through the loop);
  * Nelder-Mead (scipy.optimize.minimize) in log-gain space, clipped to the bounds;
  * random search, log-uniform over the bounds.
Reported: the training loss reached against the variations spent, the validation loss of
each method's final gains, and wall time. Figures are printed and appended to
benchmarks/RESULTS.md; nothing is asserted (this machine is shared and noisy).

Usage: python benchmarks/tune_compare.py [SPEC.toml] [--steps N]
"""

from __future__ import annotations

import argparse
import datetime
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import minimize

from ehss_jax.experiments.tune import load_tune, make_batch, make_loss, run_tune


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("spec", nargs="?", default="sweeps/tune_pid.toml")
    ap.add_argument("--steps", type=int, default=None, help="gradient steps (default: the spec's)")
    ap.add_argument("--out", default="benchmarks/RESULTS.md")
    args = ap.parse_args(argv)
    spec, cfg = load_tune(args.spec)
    if spec.precision == "float64":
        import ehss_jax

        ehss_jax.configure_cpu()
        ehss_jax.enable_x64()
    if args.steps:
        cfg.steps = args.steps
    cfg.patience = cfg.steps + 1  # the comparison runs every method to its full budget
    train = make_batch(spec, spec.seed, spec.n_samples)
    val = make_batch(spec, spec.seed + 1_000_003, cfg.validation_n)
    n_train = len(train[1])
    loss = make_loss(spec, cfg, spec.config())
    f_train = jax.jit(lambda p: loss(p, train)[0])
    f_val = jax.jit(lambda p: loss(p, val)[0])
    lo = np.log([cfg.bounds[n][0] for n in cfg.gains])
    hi = np.log([cfg.bounds[n][1] for n in cfg.gains])
    phi0 = np.log([cfg.init[n] for n in cfg.gains])
    dtype = np.float64 if spec.precision == "float64" else np.float32
    f_train(jnp.asarray(phi0, dtype)).block_until_ready()
    budget_evals = cfg.steps  # one batch evaluation per gradient step: the same variations spent
    rows = []

    t0 = time.perf_counter()
    info = run_tune(spec, cfg, Path("results/tune_compare") / spec.name, log=lambda s: None, quiet=True)
    phi_g = np.log([info["gains_after"][n] for n in cfg.gains])
    rows.append(("gradient (Adam, forward mode)", float(f_train(jnp.asarray(phi_g, dtype))),
                 float(f_val(jnp.asarray(phi_g, dtype))), cfg.steps * n_train, time.perf_counter() - t0))

    evals = []

    def f_np(p):
        p = np.clip(p, lo, hi)
        v = float(f_train(jnp.asarray(p, dtype)))
        evals.append((v, p))
        return v

    t0 = time.perf_counter()
    minimize(f_np, phi0, method="Nelder-Mead", options={"maxfev": budget_evals, "xatol": 1e-4, "fatol": 1e-6})
    best = min(evals, key=lambda e: e[0])
    rows.append(("Nelder-Mead (scipy)", best[0], float(f_val(jnp.asarray(best[1], dtype))), len(evals) * n_train,
                 time.perf_counter() - t0))

    rng = np.random.default_rng(spec.seed)
    evals.clear()
    t0 = time.perf_counter()
    f_np(phi0)
    for _ in range(budget_evals - 1):
        f_np(rng.uniform(lo, hi))
    best = min(evals, key=lambda e: e[0])
    rows.append(("random search (log-uniform)", best[0], float(f_val(jnp.asarray(best[1], dtype))),
                 len(evals) * n_train, time.perf_counter() - t0))

    start = (float(f_train(jnp.asarray(phi0, dtype))), float(f_val(jnp.asarray(phi0, dtype))))
    lines = [f"\n## Tuning: gradient vs derivative-free ({spec.name}, {datetime.date.today().isoformat()})\n",
             f"`python benchmarks/tune_compare.py {args.spec}`: controller {cfg.controller}, tuned "
             f"{', '.join(cfg.gains)}; loss {cfg.loss} over {n_train} training runs ({spec.precision}, "
             f"{spec.duration:g} s); budget {budget_evals} batch evaluations each; JAX {jax.__version__} on "
             f"{jax.devices()[0].platform} ({len(jax.devices())} device). Start: training {start[0]:.4g}, "
             f"validation {start[1]:.4g}.\n",
             "| method | training loss reached | validation loss | variations simulated | wall s |",
             "|---|---|---|---|---|"]
    for name, tr, va, n, w in rows:
        lines.append(f"| {name} | {tr:.4g} | {va:.4g} | {n} | {w:.1f} |")
    lines.append("\nThe gradient method's variations each carry one tangent per tuned gain (forward mode), "
                 "so its wall time per variation is higher; the table shows both.\n")
    text = "\n".join(lines)
    print(text)
    with open(args.out, "a") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    sys.exit(main())
