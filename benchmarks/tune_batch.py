"""What a tuning evaluation costs in time: forward passes of several points at once, and gradients
against their charge (benchmarks/RESULTS.md, session 23).

For one tune spec, at its start gains, best of three runs after each compile:

* the training loss on 1 to 4 copies of the training batch in one program (one point per copy;
  ``tune.batch_trials`` evaluates three): the time per copy shows how far a forward pass of a
  tuning batch is set by XLA's per-fusion dispatch rather than by arithmetic;
* the tail gradient (stability-informed and pathwise) in the spec's mode, in forward passes
  of the whole batch, beside what ``nominal_grad_cost`` charges for it.

Figures are printed; nothing is asserted.
Usage: python benchmarks/tune_batch.py [SPEC.toml]   (default sweeps/tune_wfc.toml)
"""

from __future__ import annotations

import sys
import time

import ehss_jax

ehss_jax.configure_cpu()
ehss_jax.enable_x64()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ehss_jax.experiments import accuracy, tune as T  # noqa: E402
from ehss_jax.experiments.spec import load_spec  # noqa: E402


def best(fn, *args, reps=3):
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return min(ts)


def main(path="sweeps/tune_wfc.toml"):
    spec = load_spec(path)
    cfg = T.tune_config(spec)
    cfg.method = "gradient"
    if spec.substeps == "auto":
        spec = accuracy.resolved(spec, accuracy.choose_substeps(spec)["substeps"])
    config = spec.config()._replace(checkpoint_every=cfg.checkpoint_every if cfg.mode == "reverse" else 0)
    dtype = np.float64 if spec.precision == "float64" else np.float32
    train = T.make_batch(spec, spec.seed, spec.n_samples, corners=cfg.corners)
    n = len(train[1])
    phi = jnp.asarray(np.log([cfg.init[k] for k in cfg.gains]), dtype)
    f_loss = T.make_loss(spec, cfg, spec.config())
    print(f"{spec.name}: {n} training runs, {spec.precision}, substeps {spec.run_substeps}, mode {cfg.mode}")
    print("| points in one pass | time | per point |\n|---|---|---|")
    t1 = None
    for r in (1, 2, 3, 4):
        if r == 1:
            c = jax.jit(f_loss).lower(phi, train).compile()
            t = best(c, phi, train)
            t1 = t
        else:
            phis = jnp.tile(phi, (r, 1))
            c = jax.jit(jax.vmap(f_loss, in_axes=(0, None))).lower(phis, train).compile()
            t = best(c, phis, train)
        print(f"| {r} | {t:.3f} s | {t / r:.3f} s ({t / r / t1:.2f} of one) |", flush=True)
    _, aux = jax.jit(f_loss)(phi, train)
    print("\n| tail gradient | rows | time | forward passes | charged |\n|---|---|---|---|---|")
    w = jnp.int32(spec.n_steps)
    plan = T.tail_gradient(spec, cfg, config, n, False)
    if plan is None:
        print("no tail gradient for this loss")
        return
    m, fg = plan  # the programs run_tune compiles: one gradient program for both fields, the analysis its own
    idx = T.plan_rows(np.asarray(aux["rows"]["needed"]), m)
    sub, tail = T._gather(train, idx), jnp.asarray(np.asarray(aux["rows"]["tail"])[idx])
    keep = jnp.ones(m, dtype)
    grad_c = jax.jit(fg).lower(phi, sub, tail, w, keep, T.no_direction(m, len(phi), dtype)).compile()
    dir_c = jax.jit(T.make_direction(spec, cfg, config)).lower(phi, sub).compile() if cfg.stability else None
    for informed in (True, False):
        if informed and dir_c is None:
            continue
        g = T.field_gradient(grad_c, dir_c, informed, len(phi), dtype)
        t = best(g, phi, sub, tail, w, keep)
        kind = "stability-informed" if informed else "pathwise"
        print(f"| {kind} | {m} of {n} | {t:.3f} s | {t / t1:.2f} | {T.nominal_grad_cost(cfg, informed) * m / n:.2f} |",
              flush=True)

if __name__ == "__main__":
    main(*sys.argv[1:])
