"""The tuned designs of a multi-seed run scored on one large test set that no method saw.

Each run of ``benchmarks/tune_seeds.py`` validates its design on the spec's ``validation_n``
held-out plants (32 on the robust specs; x the spec's scenarios, plus the box's directed
corners), drawn with that run's own seed. A
method's verdict is its mean validation loss over the seeds. Two sources of noise enter
it:

* which design a method reaches from each seed's training batch (the method's own spread);
* how the seed's few validation plants happen to rank the designs (the measure's spread).

The second can be cut by scoring every design on one common, much larger set of plants.
That set is drawn with a fixed seed, unrelated to any run's training or validation seed.
It uses the same spec, loss, sensors and scenarios, and the directed corners.
What remains is the first source alone, which is what the comparison is about. The script
also prints each method's paired difference against the gradient, per seed, with a
bootstrap interval over the seeds. A gap whose interval covers zero is not a verdict.

Every design is scored by ``run_tune`` with ``--method none``: the public path, so it is
scored as ``ehss tune SPEC --method none --gains FILE`` would score it. The test batch
replaces that path's held-out batch.

Usage:
    python benchmarks/tune_test_set.py SPEC.toml RUNS_DIR [--plants 256] [--test-seed 777000000]
                                       [--substeps N] [--methods gradient,nelder-mead,cmaes] [--out FILE]

RUNS_DIR holds ``<seed>/<method>/gains.json``, as tune_seeds.py writes under
results/tune_seeds/<tag>/. Without ``--substeps``, a spec with a fixed count uses it;
with "auto", the largest count the runs used. Every design is then scored at one count.
The spec's ``tune.starts`` are dropped before it is parsed: a scored design is its own gains, so
the starts play no part, and a start file that only ``make robust-gains`` writes (as in
sweeps/robust_wfc.toml) need not exist.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

# A seed no tune spec uses, so the test plants are independent of every run's training and
# validation plants (those use the run's seed and seed + 1_000_003).
TEST_SEED = 777_000_000


def bootstrap_mean_interval(d, n_boot: int = 20000, level: float = 0.95, seed: int = 0):
    """(low, high) of the mean of ``d`` by the percentile bootstrap over its entries."""
    d = np.asarray(d, float)
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), size=(n_boot, len(d)))].mean(axis=1)
    return tuple(np.quantile(means, [(1 - level) / 2, (1 + level) / 2]))


def _load(spec_path, gains_files=()):
    """The tune spec without its ``tune.starts`` (module docstring), through the public parser."""
    import tomllib

    from ehss_jax.experiments.tune import load_tune

    raw = tomllib.loads(Path(spec_path).read_text(encoding="utf-8"))
    tune = {k: v for k, v in raw.get("tune", {}).items() if k != "starts"}
    return load_tune(spec_path, overrides={"tune": tune}, gains_files=gains_files)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("spec")
    ap.add_argument("runs")
    ap.add_argument("--plants", type=int, default=256, help="test plants (x the spec's scenarios, plus corners)")
    ap.add_argument("--test-seed", type=int, default=TEST_SEED)
    ap.add_argument("--substeps", type=int, default=None)
    ap.add_argument("--methods", default="gradient,nelder-mead,cmaes")
    ap.add_argument("--out", default=None, help="append the table here (default: print only)")
    args = ap.parse_args(argv)

    import jax

    import ehss_jax
    from ehss_jax.experiments import accuracy
    from ehss_jax.experiments.tune import run_tune, tune_overrides

    ehss_jax.configure_cpu()
    ehss_jax.enable_x64()
    runs = Path(args.runs)
    methods = args.methods.split(",")
    seeds = sorted(int(p.name) for p in runs.iterdir() if p.is_dir() and p.name.isdigit())
    designs = {(s, m): runs / str(s) / m for s in seeds for m in methods if (runs / str(s) / m / "gains.json").exists()}
    seeds = [s for s in seeds if all((s, m) in designs for m in methods)]  # only seeds every method ran
    if not seeds:
        sys.exit(f"{runs}: no seed has gains.json for every one of {methods}")
    base, _ = _load(args.spec)
    if args.substeps:
        substeps = args.substeps
    elif base.substeps != "auto":
        substeps = int(base.substeps)
    else:
        substeps = max(json.loads((designs[k] / "summary.json").read_text())["substeps"]
                       for k in designs if k[0] in seeds)

    score, own_val = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for s in seeds:
            for m in methods:
                d = designs[(s, m)]
                spec, cfg = _load(args.spec, gains_files=(str(d / "gains.json"),))
                gains = json.loads((d / "gains.json").read_text())[cfg.controller]
                # the design's own gains, not a candidate start's or a [tune.init]'s
                cfg = dataclasses.replace(tune_overrides(cfg, method="none", max_evals=1.0, budget_s=None),
                                          init={n: gains[n] for n in cfg.gains}, starts=[],
                                          validation_n=args.plants, validation_corners=True)
                spec = accuracy.resolved(dataclasses.replace(spec, seed=args.test_seed - 1_000_003), substeps)
                info = run_tune(spec, cfg, Path(tmp) / f"{s}-{m}", log=lambda x: None, quiet=True)
                score[(s, m)] = info["validation_after"]
                own_val[(s, m)] = json.loads((d / "summary.json").read_text())["validation_after"]
                print(f"seed {s} {m:12s} test {score[(s, m)]:.5g}  (its own validation {own_val[(s, m)]:.5g})", flush=True)

    n_test = info["validation_runs"]
    lines = [f"\n### {base.name}: every design on one test set ({datetime.date.today().isoformat()})\n",
             f"`python benchmarks/tune_test_set.py {args.spec} {args.runs} --plants {args.plants} "
             f"--test-seed {args.test_seed}`; {n_test} test runs ({args.plants} plants x {len(base.scenarios)} "
             f"scenarios, plus the directed corners), {substeps} substeps, {base.precision}, JAX {jax.__version__}. "
             "Test loss (the run's own validation loss in parentheses):\n",
             "| seed | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for s in seeds:
        lines.append(f"| {s} | " + " | ".join(f"{score[(s, m)]:.5g} ({own_val[(s, m)]:.4g})" for m in methods) + " |")
    mean = {m: float(np.mean([score[(s, m)] for s in seeds])) for m in methods}
    vmean = {m: float(np.mean([own_val[(s, m)] for s in seeds])) for m in methods}
    lines.append("| mean | " + " | ".join(f"{mean[m]:.5g} ({vmean[m]:.4g})" for m in methods) + " |")
    if "gradient" in methods:
        for m in methods:
            if m == "gradient":
                continue
            d = [score[(s, "gradient")] - score[(s, m)] for s in seeds]
            lo, hi = bootstrap_mean_interval(d)
            wins = sum(x <= 0 for x in d)
            lines.append(f"\n- gradient minus {m}: mean {np.mean(d):+.4g} ({np.mean(d) / mean[m]:+.1%} of {m}'s), "
                         f"95 % bootstrap interval over the {len(seeds)} seeds {lo:+.4g} to {hi:+.4g}; "
                         f"the gradient at or below on {wins} of {len(seeds)} seeds")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "a", encoding="utf-8") as fh:
            fh.write(text)


if __name__ == "__main__":
    sys.exit(main())
