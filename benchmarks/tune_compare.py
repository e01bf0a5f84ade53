"""Every tuning method on the same problem and the same wall-time budget, judged on held-out plants.

For each tune spec (default: sweeps/tune_pid.toml, tune_bsc.toml, tune_wfc.toml) the
accuracy check runs once, then ``ehss tune --method M --budget-s S`` for every method
(gradient, adam, nelder-mead, cmaes, random) on exactly the same training batch, loss,
bounds and validation batch. Compilation is outside the budget and reported beside it.
Reported per method: the validation loss of its final gains (the held-out verdict), the
training loss, evaluations and closed loops spent, gradients taken and the measured price
of one gradient in forward passes. Figures are printed and appended to
benchmarks/RESULTS.md; every method's history goes to results/tune_compare/<spec>/<method>/
(the report's tuning figure reads them). Nothing is asserted: the machine is shared and noisy.

Usage: python benchmarks/tune_compare.py [SPEC.toml ...] [--budget-s S] [--methods a,b] [--validation-n N]
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

import jax

from ehss_jax.experiments import accuracy
from ehss_jax.experiments.schema import METHODS
from ehss_jax.experiments.tune import load_tune, run_tune, tune_overrides

SPECS = ["sweeps/tune_pid.toml", "sweeps/tune_bsc.toml", "sweeps/tune_wfc.toml"]
DERIVATIVE_FREE = ("nelder-mead", "cmaes", "random")


def verdict(gradient: float, best_method: str, best: float, where: str = "") -> str:
    """The target's line: the gradient method's validation loss against the best derivative-free one's."""
    return (f"\nGradient against the best derivative-free method{where} ({best_method}): {gradient:.4g} against "
            f"{best:.4g} ({gradient / best:.3f}x): {'meets' if gradient <= best else 'misses'} the target")


def emit(lines, out):
    """Print the report and append it to ``out`` (benchmarks/RESULTS.md)."""
    text = "\n".join(lines)
    print(text)
    with open(out, "a") as f:
        f.write(text + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("specs", nargs="*", default=SPECS)
    ap.add_argument("--budget-s", type=float, default=None, help="wall-time budget per method (default: the spec's)")
    ap.add_argument("--methods", default=",".join(m for m in METHODS if m != "none"))  # none tunes nothing
    ap.add_argument("--validation-n", type=int, default=None, help="held-out plants (default: the spec's)")
    ap.add_argument("--out", default="benchmarks/RESULTS.md")
    args = ap.parse_args(argv)
    import ehss_jax

    ehss_jax.configure_cpu()
    ehss_jax.enable_x64()
    methods = args.methods.split(",")
    lines = [f"\n## Tuning methods at the same budget ({datetime.date.today().isoformat()})\n",
             f"`python benchmarks/tune_compare.py {' '.join(args.specs)}"
             + (f" --budget-s {args.budget_s:g}" if args.budget_s else "")
             + (f" --validation-n {args.validation_n}" if args.validation_n else "")
             + f"`; JAX {jax.__version__} on {jax.devices()[0].platform} ({len(jax.devices())} devices). "
             "The verdict is the validation loss (held-out plants) of each method's final gains, which are "
             "its best on the training batch. Compilation is outside the budget.\n"]
    for path in args.specs:
        spec, cfg = load_tune(path)
        cfg = tune_overrides(cfg, budget_s=args.budget_s, validation_n=args.validation_n)
        if spec.substeps == "auto":
            spec = accuracy.resolved(spec, accuracy.choose_substeps(spec, log=None)["substeps"])
        rows = []
        for m in methods:
            info = run_tune(spec, tune_overrides(cfg, method=m), Path("results/tune_compare") / spec.name / m,
                            log=lambda s: None, quiet=True)
            rows.append(info)
            print(f"{spec.name} {m:12s} validation {info['validation_after']:.4g} training {info['loss_after']:.4g} "
                  f"({info['stopped']}, {info['wall_s']:.1f} s)", flush=True)
        best_df = min((r for r in rows if r["method"] in DERIVATIVE_FREE),
                      key=lambda r: r["validation_after"], default=None)
        lines += [f"\n### {spec.name}: {cfg.controller}, tuned {', '.join(cfg.gains)}; {cfg.loss} loss over "
                  f"{rows[0]['train_runs']} training runs, validated on {rows[0]['validation_runs']} held-out runs "
                  f"({spec.precision}, {spec.duration:g} s, {spec.run_substeps} substeps); budget "
                  + " and ".join(x for x in (f"{cfg.budget_s:g} s" if cfg.budget_s else "",
                                             f"{cfg.max_evals:g} evaluations" if cfg.max_evals else "") if x)
                  + f" each. Start: training {rows[0]['loss_before']:.4g}, validation "
                  f"{rows[0]['validation_before']:.4g}.\n",
                  "| method | validation loss | training loss | evaluations | closed loops | gradients | "
                  "gradient price (forward passes, measured / charged) | stopped | wall s | compile s |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            price = (f"{r['grad_cost_measured']:.1f} / {r['grad_cost_charged']:.2f}" if r.get("grad_cost_measured")
                     else "-")
            lines.append(f"| {r['method']} | {r['validation_after']:.4g} | {r['loss_after']:.4g} | "
                         f"{r['evaluations']:g} | {r['closed_loops_spent']:.0f} | {r['gradients']} | {price} | "
                         f"{r['stopped']} | {r['wall_s']:.1f} | {r['compile_s']:.1f} |")
        if best_df is not None:
            g = next(r for r in rows if r["method"] == "gradient") if "gradient" in methods else None
            if g is not None:
                lines.append(verdict(g["validation_after"], best_df["method"], best_df["validation_after"]) + ".\n")
    emit(lines, args.out)


if __name__ == "__main__":
    sys.exit(main())
