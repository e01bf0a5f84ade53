"""How far the accuracy check's verdict carries: its counts tested on many held-out design rows.

The check (ehss_jax/experiments/accuracy.py) certifies a count on its probes and tests it on
``holdout_rows`` design rows. This draws many more design rows per controller (quantiser
and noise off, as the probes run) and judges each as the check judges a probe:

* ill-conditioned when its runs at 8n and 8n + 1 substeps differ by more than a quarter of
  the tolerance (left out);
* beyond the tolerance when its run at n is more than ``tolerance_um`` from its 8n run.

It prints, per controller and count: the rows left out, the share beyond (with the check's
one-sided 95 % bound), the largest and 99th-percentile deviation, and how far the row's RMSE
moves against 8n, with clean sensors and with the spec's own (bench) sensors.

Usage:
    python benchmarks/bench_holdout.py [SPEC] [--rows N] [--counts pid=2,bsc=3,wfc=4 | --counts 4,8]
                                       [--precision float32|float64] [--seed S]

Without --counts the check's own choice is used (it runs first). Session 26 measured
sweeps/monte_carlo.toml with 512 rows (benchmarks/RESULTS.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("spec", nargs="?", default=str(ROOT / "sweeps" / "monte_carlo.toml"))
    ap.add_argument("--rows", type=int, default=512)
    ap.add_argument("--counts", default=None)
    ap.add_argument("--precision", choices=("float32", "float64"), default=None)
    ap.add_argument("--seed", type=int, default=12345)
    args = ap.parse_args(argv)

    import ehss_jax as E

    E.configure_cpu()
    if args.precision == "float64":
        E.enable_x64()
    from ehss_jax.experiments import accuracy
    from ehss_jax.experiments.spec import load_spec
    from ehss_jax.experiments.variations import plant_samples, rows

    spec = load_spec(args.spec)
    if args.precision:
        spec = dataclasses.replace(spec, precision=args.precision)
    tol = spec.tolerance_um
    if args.counts is None:
        rec = accuracy.choose_substeps(spec)
        counts = {c: [n] for c, n in rec["substeps_by_controller"].items()}
    elif "=" in args.counts:
        counts = {k: [int(v)] for k, v in (p.split("=") for p in args.counts.split(","))}
    else:
        counts = {c: [int(v) for v in args.counts.split(",")] for c in spec.controllers}
    rng = np.random.default_rng(args.seed)
    samples = plant_samples(spec)
    per = spec.rows_per_controller
    print(f"{spec.name}, {spec.precision}, {args.rows} design rows per controller (seed {args.seed}), "
          f"tolerance {tol:g} um")
    print("| controller | n | ill-conditioned | beyond | share bound 95 % | largest um | p99 um | "
          "RMSE diff clean: largest um | bench: median rel | bench: p99 rel | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for ci, ctrl in enumerate(spec.controllers):
        pick = np.sort(rng.choice(per, size=min(args.rows, per), replace=False))
        if ctrl not in counts:
            continue
        every = rows(spec, ci * per, (ci + 1) * per, samples)
        bench = {k: np.asarray(v)[pick] for k, v in every.items()}
        clean = accuracy.quiet(bench)
        for n in counts[ctrl]:
            t0 = time.perf_counter()
            v = accuracy.held_out_verdict(spec, ctrl, clean, n, tol)  # the check's own judgement
            k, m, up = v["beyond_tolerance"], v["well_conditioned"], v["share_beyond_upper"]
            b_n = accuracy._run_full(spec, ctrl, bench, n, None)[2]
            b_r = accuracy._run_full(spec, ctrl, bench, 8 * n, None)[2]
            rel = np.abs(b_n - b_r) / np.maximum(np.abs(b_r), 1e-12)
            rel = rel[np.isfinite(rel)]
            print(f"| {ctrl} | {n} | {len(pick) - m} of {len(pick)} | {k} of {m} ({100 * k / max(m, 1):.2g} %) | "
                  f"{'-' if up is None else f'{100 * up:.2g} %'} | {v['max_dev_um']:.3g} | "
                  f"{v['p99_dev_um']:.3g} | {v['max_rmse_diff_um']:.3g} | "
                  f"{np.median(rel):.2g} | {np.percentile(rel, 99):.2g} | {time.perf_counter() - t0:.0f} |",
                  flush=True)


if __name__ == "__main__":
    main()
