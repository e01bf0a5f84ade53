"""A listed scenario as one value per block against a column per row, side by side.

For each controller, the first chunk of sweeps/monte_carlo.toml (10,240 rows of one scenario,
float32, 5 s) runs through ``simulate.run_blocks`` on every local device, once with the
sweep's per-block mask (``uniform``, from ``variations.block_shared_columns``) and once with
every scenario field a column per row. Rounds alternate between the two, at the counts given
(default PID 2, BSC 3, w/FC 4: the accuracy check's choice since session 33). Prints the
seconds per round, the ratio of the medians, and whether the metrics are bit-identical;
appends them to benchmarks/RESULTS.md.
Usage: python benchmarks/bench_blocks.py [rounds] [pid=2,bsc=3,wfc=4]
"""

from __future__ import annotations

import datetime
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    rounds = int(argv[0]) if argv else 3
    counts = dict(kv.split("=") for kv in argv[1].split(",")) if len(argv) > 1 else {"pid": 2, "bsc": 3, "wfc": 4}
    counts = {c: int(n) for c, n in counts.items()}
    import ehss_jax as E

    E.configure_cpu()
    import jax

    from ehss_jax.experiments import accuracy
    from ehss_jax.experiments import sweep as S
    from ehss_jax.experiments.spec import load_spec
    from ehss_jax.experiments.variations import plant_samples, shared_columns
    from ehss_jax.simulate import run_blocks

    spec = accuracy.resolved(load_spec(ROOT / "sweeps" / "monte_carlo.toml"), counts)
    samples, shared = plant_samples(spec), shared_columns(spec)
    first = {}
    for c in S.plan_chunks(spec, spec.chunk_size):
        first.setdefault(c.controller, c)
    lines = []
    for ctrl in counts:
        c = first[ctrl]
        _, _, batch, uniform, ids = S._chunk_inputs(spec, c, samples, shared)
        cfg = spec.sweep_config(ctrl)
        variants = {"per block": uniform, "per row": None}
        out, times = {}, {k: [] for k in variants}
        for k, u in variants.items():  # warm-up: compile and load onto every device
            run_blocks(ctrl, cfg, batch, *ids, spec.seed, spec.block, uniform=u)
        for _ in range(rounds):
            for k, u in variants.items():
                t0 = time.perf_counter()
                out[k] = run_blocks(ctrl, cfg, batch, *ids, spec.seed, spec.block, uniform=u).metrics
                times[k].append(time.perf_counter() - t0)
        same = all(np.array_equal(a, b, equal_nan=True) for a, b in zip(out["per block"], out["per row"]))
        ratio = statistics.median(times["per row"]) / statistics.median(times["per block"])
        line = (f"| {ctrl} ({counts[ctrl]}) | {', '.join(f'{t:.2f}' for t in times['per row'])} | "
                f"{', '.join(f'{t:.2f}' for t in times['per block'])} | {ratio:.2f} | {'yes' if same else 'NO'} |")
        print(line, flush=True)
        lines.append(line)
    head = (f"\n## A listed scenario per block against per row ({datetime.date.today()}, "
            f"`python benchmarks/bench_blocks.py {rounds}`)\n\n"
            f"JAX {jax.__version__}, {jax.devices()[0].platform} x {len(jax.local_devices())} devices; the first "
            f"{spec.chunk_size}-row chunk of sweeps/monte_carlo.toml per controller, blocks of {spec.block}, "
            f"{spec.precision}, rounds alternating.\n\n"
            "| controller (substeps) | a column per row [s] | one value per block [s] | ratio of medians | same bits |\n"
            "|---|---|---|---|---|\n")
    with open(ROOT / "benchmarks" / "RESULTS.md", "a") as f:
        f.write(head + "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
