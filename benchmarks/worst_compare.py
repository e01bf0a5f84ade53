"""Worst-case search against sampling: found against sampled worst RMSE, per controller and budget.

For sweeps/monte_carlo.toml's box and scenarios (or another spec and its dataset), ``ehss worst``
runs with each set of sensitivity windows, with and without the dataset's worst rows as
starts. Reported per controller: the worst RMSE found (re-simulated), the worst of the
whole sample, the worst of the sample's first plants at the climb's own budget (a prefix of
a scrambled Sobol' sequence is itself a valid design: sampling at equal cost), the closed
loops spent and their share of the sample's. Printed and appended to benchmarks/RESULTS.md.
Nothing is asserted: it is a measurement.

Usage: python benchmarks/worst_compare.py [--spec S] [--dataset DIR] [--windows full,0.1;full;0.1] [--starts N] [--steps K]
"""

from __future__ import annotations

import argparse
import datetime
import math
import sys
from pathlib import Path

import jax
import numpy as np
import pandas as pd


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default="sweeps/monte_carlo.toml")
    ap.add_argument("--dataset", default="results/monte_carlo")
    ap.add_argument("--windows", default="full,0.1;full;0.1", help="';'-separated window sets")
    ap.add_argument("--starts", type=int, default=24)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--out", default="benchmarks/RESULTS.md")
    args = ap.parse_args(argv)
    import ehss_jax

    ehss_jax.configure_cpu()
    ehss_jax.use_compilation_cache()
    from ehss_jax.experiments.spec import load_spec
    from ehss_jax.experiments.worst import run_worst

    spec = load_spec(args.spec)
    if spec.precision == "float64":
        ehss_jax.enable_x64()
    if not Path(args.dataset, "_dataset.json").is_file():
        sys.exit(f"{args.dataset}: no dataset; run `make sweep` (or ehss sweep {args.spec}) first")
    df = pd.read_parquet(args.dataset, columns=["controller", "sample_id", "rmse_mm", "diverged"])
    n_scen = len(spec.scenarios)
    corners = corner_worst(spec)
    lines = [f"\n## Worst-case search against sampling ({datetime.date.today().isoformat()}, "
             f"`python benchmarks/worst_compare.py`)\n",
             f"{args.spec}, {spec.precision}, dataset {args.dataset}; {args.starts} starts x {args.steps} steps; "
             f"JAX {jax.__version__} on {jax.devices()[0].platform} ({len(jax.devices())} devices). "
             "'equal-budget sample': the worst of the sample's first plants whose closed loops equal the "
             "climb's. Found figures are re-simulations of the found plants on every scenario. "
             "Directed corners (the box's stiff, least-damped, soft and soft-sticky corners on every scenario, "
             "20 closed loops): worst RMSE " + ", ".join(f"{c} {v:.3f} mm" for c, v in corners.items()) + ".\n",
             "| controller | windows | starts from dataset | found worst [mm] | destabilising found | "
             "sampled worst [mm] | equal-budget sample worst [mm] | closed loops spent | share of sample |",
             "|---|---|---|---|---|---|---|---|---|"]
    for wset in args.windows.split(";"):
        windows = tuple(None if w == "full" else float(w) for w in wset.split(","))
        for use_ds in (False, True):
            out = run_worst(spec, dataset=args.dataset if use_ds else None, n_starts=args.starts, steps=args.steps,
                            windows_s=windows, out_dir=Path("results/worst_compare") / f"{wset}_{int(use_ds)}",
                            log=lambda s: None, quiet=True)
            for s in out:
                g = df[df["controller"] == s["controller"]]
                k = max(1, int(math.ceil(s["closed_loops_spent"] / n_scen)))
                pre = g[g["sample_id"] < k]
                fin = pre["rmse_mm"][~pre["diverged"]]
                row = (f"| {s['controller']} | {wset} | {s['starts_from_dataset']} | {s['found_worst_rmse_mm']:.3f} | "
                       f"{s['found_destabilising']} | {g['rmse_mm'][~g['diverged']].max():.3f} | "
                       f"{fin.max():.3f} ({k} plants, {int(pre['diverged'].sum())} diverged) | "
                       f"{s['closed_loops_spent']:.0f} | {100 * s['closed_loops_spent'] / len(g):.1f} % |")
                print(row, flush=True)
                lines.append(row)
    text = "\n".join(lines) + "\n"
    print(text)
    with open(args.out, "a") as f:
        f.write(text)


def corner_worst(spec) -> dict:
    """{controller: worst RMSE [mm] over the box's directed corners on every scenario} (a cheap baseline)."""
    from ehss_jax.experiments import accuracy
    from ehss_jax.experiments.tune import ID_KEYS
    from ehss_jax.experiments.worst import _run, _with_ratio, templates

    if spec.substeps == "auto":
        spec = accuracy.resolved(spec, accuracy.choose_substeps(spec, log=None)["substeps"])
    out = {}
    for ctrl in spec.controllers:
        temps = templates(spec, ctrl)
        parts = []
        for c in accuracy.directed_corners(spec).values():
            for si, t in temps.items():
                one = {k: np.asarray(v).copy() for k, v in t.items()}
                for p, v in c.items():
                    one[p] = np.array([v])
                parts.append(_with_ratio(one))
        cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        dt = np.float64 if spec.precision == "float64" else np.float32
        m = _run(spec, ctrl, {k: v.astype(dt) for k, v in cols.items() if k not in ID_KEYS},
                 cols["sample_id"], cols["scenario_index"])
        r = np.where(m["diverged"], np.inf, m["rmse_mm"])
        out[ctrl] = float(np.max(r))
    return out


if __name__ == "__main__":
    main()
