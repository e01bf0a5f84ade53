"""How the bench-sensor rows of an auto sweep compare with the same rows at 8x the substeps.

Under bench sensors the 1 um quantiser turns a rounding difference into another noise
draw, so rows are compared statistically: per controller, the median and the 99th
percentile of |RMSE(n) - RMSE(8n)| / RMSE(8n), and the share of rows within
max(1 um, 1 %), over the first N plants of sweeps/monte_carlo.toml (all scenarios).
The count n is the accuracy check's choice. Printed and appended to benchmarks/RESULTS.md.
Usage: python benchmarks/bench_rows.py [N]
"""

from __future__ import annotations

import datetime
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    n_plants = int(argv[0]) if argv else 1024
    import ehss_jax as E

    E.configure_cpu()
    import pandas as pd

    from ehss_jax.experiments import accuracy
    from ehss_jax.experiments.spec import load_spec
    from ehss_jax.experiments.sweep import compute_chunk, plan_chunks
    from ehss_jax.experiments.variations import plant_samples, shared_columns

    spec = load_spec(ROOT / "sweeps" / "monte_carlo.toml")
    if n_plants % 2 or spec.n_plants % n_plants:
        raise SystemExit(f"N must be even and divide {spec.n_plants}")
    import dataclasses

    # one chunk per scenario's first N plants, two blocks so that both of 2 devices work (the
    # rows then round unlike the dataset's blocks of 2560, which does not matter for n against 8n)
    spec = dataclasses.replace(spec, chunk_size=n_plants, block=n_plants // 2)
    rec = accuracy.choose_substeps(spec)
    by = rec["substeps_by_controller"]  # each controller at its own count, as the sweep runs it
    spec = accuracy.resolved(spec, by)
    samples, shared = plant_samples(spec), shared_columns(spec)
    frames = {}
    for factor in (1, accuracy.REF_FACTOR):
        count = ", ".join(f"{c} {factor * k}" for c, k in by.items())
        s = accuracy.resolved(spec, {c: factor * k for c, k in by.items()})
        t0 = time.perf_counter()
        parts = []
        for c in plan_chunks(s, s.chunk_size):
            local = c.start % s.rows_per_controller
            if local % s.n_plants >= n_plants:  # chunks hold one scenario's plants in order
                continue
            cols, _, metrics, _ = compute_chunk(s, c, samples, shared)
            keep = (cols["sample_id"] < n_plants)
            parts.append(pd.DataFrame({"variation_id": cols["variation_id"][keep], "controller": cols["controller"][keep],
                                       "rmse_mm": metrics["rmse_mm"][keep], "diverged": metrics["diverged"][keep]}))
        frames[factor] = pd.concat(parts).set_index("variation_id").sort_index()
        print(f"{count} substeps: {len(frames[factor])} rows in {time.perf_counter() - t0:.1f} s", flush=True)
    a, b = frames[1], frames[accuracy.REF_FACTOR]
    n = ", ".join(f"{c} {k}" for c, k in by.items())
    n8 = ", ".join(f"{c} {accuracy.REF_FACTOR * k}" for c, k in by.items())
    lines = [f"\n## Bench-sensor rows at the auto count against 8x ({datetime.date.today().isoformat()}, "
             f"`python benchmarks/bench_rows.py {n_plants}`)\n",
             f"sweeps/monte_carlo.toml, first {n_plants} plants x 5 scenarios, float32, bench sensors, blocks of "
             f"{n_plants // 2}: {n} substeps "
             f"(the check's choice, certified={rec['certified']}) against {n8}.", "",
             "| controller | rows | both finite | median rel. RMSE difference | p99 | within max(1 um, 1 %) | "
             "diverged in one only |", "|---|---|---|---|---|---|---|"]
    for ctrl in spec.controllers:
        sa, sb = a[a.controller == ctrl], b[b.controller == ctrl]
        ok = ~sa.diverged & ~sb.diverged
        d = np.abs(sa.rmse_mm[ok] - sb.rmse_mm[ok])
        rel = d / sb.rmse_mm[ok]
        within = (d <= np.maximum(1e-3, 0.01 * sb.rmse_mm[ok])).mean()
        lines.append(f"| {ctrl} | {len(sa)} | {int(ok.sum())} | {np.median(rel):.2e} | {np.quantile(rel, 0.99):.2e} | "
                     f"{100 * within:.1f} % | {int((sa.diverged != sb.diverged).sum())} |")
    text = "\n".join(lines) + "\n"
    print(text)
    with open(ROOT / "benchmarks" / "RESULTS.md", "a") as f:
        f.write(text)


if __name__ == "__main__":
    main()
