"""What compiling each time loop as one function buys: XLA's default against ``configure_cpu``'s.

``ehss_jax.configure_cpu()`` raises XLA's CPU ``small_while_loop_byte_threshold`` from its
default (1 KiB) to ``SMALL_LOOP_BYTES``, so a closed loop's whole ``lax.scan`` is emitted as
one function instead of a loop body of separately dispatched fusions (ehss_jax/_platform.py).
The threshold is read when JAX's backend starts, so each setting runs in its own interpreter:
one child process per setting, alternated over ``--rounds`` so that a slow spell of the
shared machine falls on both. Each child times, after one untimed call, the fastest of
``--repeats`` calls of:

* tune_wfc's programs at a fixed substep count (float64, the spec's 70 training runs): the
  forward pass of the loss, and the gradients the tuner's steps take (the CVaR tail's
  sub-batch, stability-informed and plain pathwise, reverse mode), from the programs
  ``run_tune`` compiles: one gradient program for both fields and the stability analysis;
* tune_pid's forward pass and its forward-mode tail gradient (3 gains);
* one sweep block per controller (float32, bench sensors, ``--block`` rows, 1 s), the
  program ``ehss sweep`` runs (``benchmarks/bench.py``'s ``engine_rate``).

Each child also reports each program's compile time (JAX's persistent cache is off in the
children), the first round's printed, and how many hoisted loops (``xla_cpu_small_call``) its compiled w/FC
forward pass holds, so a setting that did not reach XLA shows as 0 rather than as a
mysteriously small ratio. Figures are printed and appended to benchmarks/RESULTS.md (or
``--out``); nothing is asserted.

Usage: python benchmarks/small_loop.py [--substeps 4] [--rounds 2] [--repeats 5] [--block 2560] [--out FILE]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
XLA_DEFAULT_BYTES = 1024  # XLA's own small_while_loop_byte_threshold (tests/test_package.py checks it hoists nothing)


def _tune_programs(spec_path, ctrl, substeps, repeats):
    """{program: seconds} for one tune spec at a fixed count, the compile time of each program
    (``compile``), and the hoisted-loop count."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ehss_jax.experiments import accuracy
    from ehss_jax.experiments import tune as T
    from tune_batch import best  # the fastest of reps calls after an untimed one (benchmarks/ is on the path)

    spec, cfg = T.load_tune(spec_path)
    spec = accuracy.resolved(spec, {ctrl: substeps})
    config = spec.config()._replace(checkpoint_every=cfg.checkpoint_every if cfg.mode == "reverse" else 0)
    dtype = np.float64 if spec.precision == "float64" else np.float32
    train = T.make_batch(spec, spec.seed, spec.n_samples, corners=cfg.corners, plants=cfg.plants)
    n, k = len(train[1]), len(cfg.gains)
    phi = jnp.asarray(np.log([cfg.init[g] for g in cfg.gains]), dtype)
    comp = {}

    def compiled(label, fn, *example):
        t = time.perf_counter()
        c = jax.jit(fn).lower(*example).compile()
        comp[label] = time.perf_counter() - t
        return c

    fwd = compiled("forward", T.make_loss(spec, cfg, spec.config()), phi, train)
    out = {"runs": n, "forward": best(lambda: fwd(phi, train)[0], reps=repeats),
           "hoisted": fwd.as_text().count("xla_cpu_small_call"), "compile": comp}
    # the programs run_tune compiles: one tail gradient program both fields share, and the
    # stability analysis's own (tune.make_direction) for the informed field
    m, fg = T.tail_gradient(spec, cfg, config, n, False)
    sub = (T._gather(train, np.arange(m)), jnp.zeros(m, bool), jnp.int32(spec.n_steps), jnp.ones(m, dtype))
    grad_c = compiled("gradient program (both fields)", fg, phi, *sub, T.no_direction(m, k, dtype))
    dir_c = compiled("stability analysis", T.make_direction(spec, cfg, config), phi, sub[0]) if cfg.stability else None
    out["tail_runs"] = m
    for label, informed in (("gradient, informed", True), ("gradient, pathwise", False)):
        if informed and not cfg.stability:
            continue
        g = T.field_gradient(grad_c, dir_c, informed, k, dtype)
        out[label] = best(lambda: g(phi, *sub), reps=repeats)
    return out


def child(substeps, repeats, block):
    import ehss_jax

    ehss_jax.configure_cpu()
    ehss_jax.enable_x64()
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench import engine_rate

    res = {"flags": os.environ.get("XLA_FLAGS", "")}
    res["tune_wfc"] = _tune_programs(str(ROOT / "sweeps/tune_wfc.toml"), "wfc", substeps, repeats)
    res["tune_pid"] = _tune_programs(str(ROOT / "sweeps/tune_pid.toml"), "pid", substeps, repeats)
    rates = {c: engine_rate(c, block, "float32", 1.0, block=block, reps_s=2.0, substeps=substeps)
             for c in ("pid", "bsc", "wfc")}
    res["sweep"] = {c: r["run_s"] for c, r in rates.items()}
    res["sweep_compile"] = {c: r["compile_s"] for c, r in rates.items()}
    print("RESULT " + json.dumps(res))


def run_child(threshold, args):
    """One interpreter at ``threshold``; the other flags as configure_cpu sets them."""
    env = dict(os.environ)
    env.pop("EHSS_JAX_PLATFORM_DEFAULTS", None)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # compile times are of real compiles
    opt = f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={threshold}"
    env["XLA_FLAGS"] = " ".join(x for x in (env.get("XLA_FLAGS", ""), opt) if x)
    cmd = [sys.executable, __file__, "--child", "--substeps", str(args.substeps), "--repeats", str(args.repeats),
           "--block", str(args.block)]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
    line = next((x for x in p.stdout.splitlines() if x.startswith("RESULT ")), None)
    if p.returncode or line is None:
        sys.exit(f"child at threshold {threshold} failed (exit {p.returncode}):\n{p.stderr[-3000:]}")
    return json.loads(line[len("RESULT "):])


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--substeps", type=int, default=4, help="substeps of every program (tune_wfc's auto check picks 2 to 6)")
    ap.add_argument("--rounds", type=int, default=2, help="children per setting, alternated")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per program (the fastest is kept)")
    ap.add_argument("--block", type=int, default=2560, help="rows of each sweep block")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/RESULTS.md"))
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(args.substeps, args.repeats, args.block)

    import jax
    from ehss_jax._platform import SMALL_LOOP_BYTES
    from tune_compare import emit

    settings = {"XLA default": XLA_DEFAULT_BYTES, "configure_cpu": SMALL_LOOP_BYTES}
    got = {k: [] for k in settings}
    t0 = time.perf_counter()
    for r in range(args.rounds):
        order = list(settings) if r % 2 == 0 else list(settings)[::-1]
        for k in order:
            got[k].append(run_child(settings[k], args))
            print(f"round {r + 1}, {k}: done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)

    def best(k, path):  # the fastest over the rounds
        return min(res[path[0]][path[1]] for res in got[k])

    rows = []
    wfc, pid = got["configure_cpu"][0]["tune_wfc"], got["configure_cpu"][0]["tune_pid"]
    for spec, res in (("tune_wfc", wfc), ("tune_pid", pid)):
        for prog in ("forward", "gradient, informed", "gradient, pathwise"):
            if prog in res:
                runs = res["runs"] if prog == "forward" else res["tail_runs"]
                rows.append((f"{spec} {prog} ({runs} runs)", (spec, prog)))
    for c in ("pid", "bsc", "wfc"):
        rows.append((f"sweep block, {c} ({args.block} rows, float32, 1 s)", ("sweep", c)))
    lines = [f"\n## Each time loop as one function, side by side ({datetime.date.today().isoformat()})\n",
             f"`python benchmarks/small_loop.py --substeps {args.substeps} --rounds {args.rounds} "
             f"--repeats {args.repeats} --block {args.block}`; JAX {jax.__version__}, {os.cpu_count()} CPUs. "
             f"One interpreter per setting and round, alternated; each figure the fastest of "
             f"{args.repeats} calls after a warm-up, the best over the rounds; {args.substeps} substeps "
             "everywhere, tune programs in float64.\n",
             f"| program | XLA default ({XLA_DEFAULT_BYTES} B) s | configure_cpu ({SMALL_LOOP_BYTES:.0e} B) s | speed-up |",
             "|---|---|---|---|"]
    for label, path in rows:
        a, b = best("XLA default", path), best("configure_cpu", path)
        lines.append(f"| {label} | {a:.4f} | {b:.4f} | {a / b:.2f}x |")
    lines += ["", "Compile time of each program (the first round's interpreter, no persistent cache):", "",
              f"| program | XLA default s | configure_cpu s | ratio |", "|---|---|---|---|"]
    for spec in ("tune_wfc", "tune_pid"):
        for prog, a in got["XLA default"][0][spec]["compile"].items():
            b = got["configure_cpu"][0][spec]["compile"][prog]
            lines.append(f"| {spec} {prog} | {a:.1f} | {b:.1f} | {b / a:.2f}x |")
    for c in ("pid", "bsc", "wfc"):
        a, b = (got[k][0]["sweep_compile"][c] for k in settings)
        lines.append(f"| sweep block, {c} | {a:.1f} | {b:.1f} | {b / a:.2f}x |")
    ratio = {k: best(k, ("tune_wfc", "gradient, informed")) / best(k, ("tune_wfc", "forward")) for k in settings}
    lines.append("")
    lines.append("- tune_wfc's informed gradient in forward passes of the training batch: "
                 + ", ".join(f"{k} {v:.2f}" for k, v in ratio.items()) + " (issue 12's limit: 8).")
    lines.append("- hoisted loops in the compiled w/FC forward pass: "
                 + ", ".join(f"{k} {sorted({r['tune_wfc']['hoisted'] for r in got[k]})}" for k in settings) + ".")
    emit(lines, args.out)


if __name__ == "__main__":
    main()
