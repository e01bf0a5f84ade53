"""Peak memory of one tuning gradient against the horizon: forward mode, naive reverse mode and
reverse mode through a checkpointed scan, from XLA's memory analysis of the compiled programs
(arguments + outputs + temporaries), with one timed run each.

Usage: python benchmarks/tune_memory.py [SPEC.toml]   (appends to benchmarks/RESULTS.md)
"""

from __future__ import annotations

import datetime
import math
import sys
import time

import jax
import jax.numpy as jnp

from ehss_jax.experiments.tune import divisor_near, _memory, load_tune, make_batch, make_loss


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    path = argv[0] if argv else "sweeps/tune_pid.toml"
    rows = []
    if load_tune(path)[0].precision == "float64":
        import ehss_jax

        ehss_jax.configure_cpu()
        ehss_jax.enable_x64()
    for duration in (1.0, 2.0, 4.0):
        spec, cfg = load_tune(path, overrides={"duration": duration, "settle": 0.5})
        batch = make_batch(spec, spec.seed, spec.n_samples)
        n = spec.config().n_steps
        dtype = jnp.float64 if spec.precision == "float64" else jnp.float32
        phi = jnp.log(jnp.array([cfg.init[k] for k in cfg.gains], dtype=dtype))
        variants = {
            "forward value": (spec.config(), lambda L: (lambda p: L(p, batch)[0])),
            "forward-mode gradient (jacfwd)": (spec.config(), lambda L: jax.jacfwd(lambda p: L(p, batch)[0])),
            "reverse-mode gradient, plain scan": (spec.config(), lambda L: jax.grad(lambda p: L(p, batch)[0])),
            "reverse-mode gradient, checkpointed scan": (
                spec.config()._replace(checkpoint_every=divisor_near(n, math.sqrt(n))),
                lambda L: jax.grad(lambda p: L(p, batch)[0])),
        }
        for name, (conf, build) in variants.items():
            fn = jax.jit(build(make_loss(spec, cfg, conf)))
            compiled = fn.lower(phi).compile()
            compiled(phi)
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(phi))
            rows.append((duration, name, _memory(compiled), time.perf_counter() - t0))
            print(rows[-1], flush=True)
    base = {d: t for d, nm, _, t in rows if nm == "forward value"}
    lines = [f"\n## Tuning gradient memory against the horizon ({datetime.date.today().isoformat()})\n",
             f"`python benchmarks/tune_memory.py {path}`: {len(batch[1])} runs per batch, {spec.precision}, "
             f"{len(cfg.gains)} tuned gains, JAX {jax.__version__} on {jax.devices()[0].platform}. "
             "Memory from XLA's memory analysis of the compiled program (arguments + outputs + temporaries).\n",
             "| horizon s | program | memory MiB | run s | run / forward value |", "|---|---|---|---|---|"]
    for d, nm, mem, t in rows:
        lines.append(f"| {d:g} | {nm} | {mem / 2**20:.1f} | {t:.2f} | {t / base[d]:.1f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    with open("benchmarks/RESULTS.md", "a") as f:
        f.write(text)


if __name__ == "__main__":
    main()
