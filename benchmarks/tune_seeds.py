"""Tuning methods over several seeds of one spec: the comparison one seed cannot settle.

A wall-time budget moves every method's result by several per cent from run to run, and on
tune_wfc the verdict on the spec's own seed flipped between two runs of the same code
(benchmarks/RESULTS.md, session 11). So each method runs on the spec with each seed in turn
(other training and validation plants, other noise), with the accuracy check redone per seed
as ``ehss tune`` does, and the verdict is on the mean validation loss. The table is printed and
appended to benchmarks/RESULTS.md; histories go to results/tune_seeds/<spec>/<seed>/<method>/.

Usage: python benchmarks/tune_seeds.py SPEC.toml [...] [--seeds 4,11,12,13] [--methods gradient,nelder-mead]
       [--budget-s S] [--max-evals N] [--out FILE] [--tag NAME] [--replace]

A folder that already holds a run is not overwritten unless ``--replace`` is given: the
scripts that score designs afterwards (``tune_test_set.py``) and the figures in RESULTS.md
point at these folders, and a variant run under the same spec name (an experiment on a copy
of the spec) would otherwise replace the runs it is meant to be compared with. ``--tag``
names the folder (default: the spec's name), for such a variant.

With ``--budget-s`` alone the spec's ``max_evals`` still applies, so a method that is quick per
evaluation may stop before the wall time is spent; ``--max-evals`` set high lets every method
use the whole wall time (the equal-wall-time comparison of issue 12).
"""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

import jax

from ehss_jax.experiments import accuracy
from tune_compare import DERIVATIVE_FREE, emit, verdict  # benchmarks/ is the script's path
from ehss_jax.experiments.tune import load_tune, run_tune, tune_overrides


def with_seed(path, seed: int):
    """The tune spec at ``path`` with its seed line set to ``seed`` (so the run's recorded spec
    text, hash and provenance name the seed it ran with)."""
    import re

    from ehss_jax.experiments.spec import parse_spec
    from ehss_jax.experiments.tune import tune_config

    path = Path(path)
    text = path.read_text(encoding="utf-8")
    text, n = re.subn(r"(?m)^seed\s*=\s*\d+\s*$", f"seed = {seed}", text)
    if n != 1:
        text = f"seed = {seed}\n" + text
    spec = parse_spec(text, source=str(path), base_dir=path.parent)
    return spec, tune_config(spec)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("specs", nargs="+")
    ap.add_argument("--seeds", default="4,11,12,13")
    ap.add_argument("--methods", default="gradient,nelder-mead")
    ap.add_argument("--budget-s", type=float, default=None, help="wall-time budget per run (default: the spec's)")
    ap.add_argument("--max-evals", type=float, default=None, help="evaluation budget per run (default: the spec's)")
    ap.add_argument("--out", default="benchmarks/RESULTS.md")
    ap.add_argument("--tag", default=None, help="folder name under results/tune_seeds (default: the spec's name)")
    ap.add_argument("--replace", action="store_true", help="overwrite runs already in the folders")
    args = ap.parse_args(argv)
    if args.tag is not None and len(args.specs) > 1:
        ap.error("--tag names one spec's folder: give one spec")
    import ehss_jax

    ehss_jax.configure_cpu()
    ehss_jax.enable_x64()
    seeds = [int(s) for s in args.seeds.split(",")]
    methods = args.methods.split(",")
    lines = [f"\n## Tuning methods over seeds ({datetime.date.today().isoformat()})\n",
             f"`python benchmarks/tune_seeds.py {' '.join(args.specs)} --seeds {args.seeds} --methods {args.methods}"
             + (f" --budget-s {args.budget_s:g}" if args.budget_s else "")
             + (f" --max-evals {args.max_evals:g}" if args.max_evals else "")
             + f"`; JAX {jax.__version__} on {jax.devices()[0].platform}. Validation loss of each method's final "
             "gains; the verdict is on the mean over the seeds.\n"]
    plans = []
    for path in args.specs:
        base, cfg = load_tune(path)
        cfg = tune_overrides(cfg, budget_s=args.budget_s, max_evals=args.max_evals)
        # runs under another budget keep their own folders (the spec's own budget: the plain name)
        tag = (args.tag or base.name) + (f"-{cfg.budget_s:g}s" if args.budget_s else "") \
            + (f"-{cfg.max_evals:g}e" if args.max_evals else "")
        plans.append((path, base, cfg, tag))
    taken = [d for _, _, _, tag in plans for seed in seeds for m in methods
             if (d := Path("results/tune_seeds") / tag / str(seed) / m / "summary.json").exists()]
    if taken and not args.replace:
        print(f"tune_seeds: {len(taken)} run(s) already there, e.g. {taken[0].parent}; pass --replace to "
              "overwrite them, or --tag NAME for a folder of this run's own", file=sys.stderr)
        return 2
    for path, base, cfg, tag in plans:
        val = {m: [] for m in methods}
        for seed in seeds:
            spec, _ = with_seed(path, seed)
            if spec.substeps == "auto":
                spec = accuracy.resolved(spec, accuracy.choose_substeps(spec, log=None)["substeps"])
            for m in methods:
                info = run_tune(spec, tune_overrides(cfg, method=m),
                                Path("results/tune_seeds") / tag / str(seed) / m, log=lambda s: None, quiet=True)
                val[m].append(info["validation_after"])
                print(f"{base.name} seed {seed} {m:12s} validation {info['validation_after']:.4g} "
                      f"training {info['loss_after']:.4g} ({info['stopped']}, {info['evaluations']:.0f} evaluations, "
                      f"{info['wall_s']:.1f} s)",
                      flush=True)
        # whichever of the two limits is set; with both, whichever a method meets first
        budget = " or ".join(x for x in (f"{cfg.budget_s:g} s" if cfg.budget_s else "",
                                         f"{cfg.max_evals:g} evaluations" if cfg.max_evals else "") if x)
        lines += [f"\n### {base.name} ({cfg.controller}, {budget} per run)\n",
                  "| seed | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
        for i, seed in enumerate(seeds):
            lines.append(f"| {seed} | " + " | ".join(f"{val[m][i]:.5g}" for m in methods) + " |")
        means = {m: sum(v) / len(v) for m, v in val.items()}
        lines.append("| mean | " + " | ".join(f"{means[m]:.5g}" for m in methods) + " |")
        others = [m for m in methods if m in DERIVATIVE_FREE]
        if "gradient" in methods and others:
            best = min(others, key=means.get)
            wins = sum(val["gradient"][i] <= min(val[m][i] for m in others) for i in range(len(seeds)))
            lines.append(verdict(means["gradient"], best, means[best], " on the mean")
                         + f"; best on {wins} of {len(seeds)} seeds.\n")
    emit(lines, args.out)


if __name__ == "__main__":
    sys.exit(main())
