"""The paper's Table 2 in simulation: 5 scenarios x 3 controllers in one compiled call."""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from ..model.controllers import LABELS, NAMES
from ..model.params import Setup, SimConfig
from ..model.scenarios import DESCRIPTIONS, PAPER_COLUMNS, PAPER_TABLE2, SCENARIOS
from ..simulate import simulate, specialise

METRIC_COLUMNS = ("ptp_mm", "mse_mm2", "rmse_mm", "me_mm", "sigma_mm", "mean_mm", "u_rms", "u_peak", "sat_frac",
                  "diverged")


def _table_program(config: SimConfig):
    @jax.jit
    def run(setup: Setup, scenarios, keys):
        out = {}
        for ctrl in NAMES:
            def one(sc, k, ctrl=ctrl):
                return simulate(ctrl, setup.gains(ctrl), setup.params, sc, k, config, setup.model).metrics

            out[ctrl] = jax.vmap(one)(scenarios, keys)
        return out

    return run


def run_table(setup: Setup, config: SimConfig = SimConfig(), seed: int = 0):
    """Simulate every (scenario, controller) pair of Table 2.

    Noise keys depend on the scenario only (the three controllers see the same noise).

    Returns:
        (DataFrame with one row per pair, our metrics and the paper's, timing dict).
    """
    ids = list(SCENARIOS)
    scen = jax.tree_util.tree_map(lambda *xs: np.array(xs, dtype=float), *SCENARIOS.values())
    base = jax.random.key(seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(len(ids)))
    run = _table_program(specialise(config, setup.params))
    t0 = time.perf_counter()
    lowered = run.lower(setup, scen, keys)
    compiled = lowered.compile()
    t1 = time.perf_counter()
    out = jax.block_until_ready(compiled(setup, scen, keys))
    t2 = time.perf_counter()
    metrics = {ctrl: {k: np.asarray(v) for k, v in out[ctrl]._asdict().items()} for ctrl in NAMES}
    rows = []
    for i, sid in enumerate(ids):
        for ctrl in NAMES:
            m = metrics[ctrl]
            row = {"scenario": sid, "description": DESCRIPTIONS[sid], "controller": ctrl}
            row.update({c: (bool(m[c][i]) if c == "diverged" else float(m[c][i])) for c in METRIC_COLUMNS})
            paper = PAPER_TABLE2.get((sid, ctrl))
            for j, c in enumerate(PAPER_COLUMNS):
                row[f"paper_{c}"] = paper[j] if paper else np.nan
            rows.append(row)
    df = pd.DataFrame(rows)
    timing = {"compile_s": t1 - t0, "run_s": t2 - t1}
    return df, timing


def ordering(df: pd.DataFrame) -> dict[str, bool]:
    """Per scenario: did RMSE(PID) > RMSE(BSC) > RMSE(w/FC) hold?"""
    verdict = {}
    for sid, g in df.groupby("scenario", sort=False):
        r = dict(zip(g["controller"], g["rmse_mm"]))
        verdict[sid] = bool(r["pid"] > r["bsc"] > r["wfc"])
    return verdict


def _num(v) -> str:
    return "-" if np.isnan(v) else f"{v:.3g}"


def format_table(df: pd.DataFrame) -> str:
    """Plain-text Table 2: ours / paper per cell (3 significant digits), with the ordering verdict."""
    verdict = ordering(df)
    heads = ("Error [mm]", "MSE [mm2]", "RMSE [mm]", "Me [mm]", "sigma [mm]")
    w = 20
    lines = [f"{'scenario':<28}{'ctrl':<6}" + "".join(f"{h:>{w}}" for h in heads),
             f"{'':<34}" + "".join(f"{'ours / paper':>{w}}" for _ in heads)]
    for sid in dict.fromkeys(df["scenario"]):
        g = df[df["scenario"] == sid]
        for k, (_, r) in enumerate(g.iterrows()):
            name = r["description"] if k == 0 else ""
            cells = ["diverged" if r["diverged"] else f"{_num(r[c])} / {_num(r[f'paper_{c}'])}"
                     for c in PAPER_COLUMNS]
            lines.append(f"{name:<28}{LABELS[r['controller']]:<6}" + "".join(f"{c:>{w}}" for c in cells))
        r = dict(zip(g["controller"], g["rmse_mm"]))
        held = "holds" if verdict[sid] else "does NOT hold"
        lines.append(f"{'':<34}RMSE(PID) > RMSE(BSC) > RMSE(w/FC) {held} "
                     f"({_num(r['pid'])} / {_num(r['bsc'])} / {_num(r['wfc'])} mm)")
    lines.append(f"ordering held in {sum(verdict.values())} of {len(verdict)} scenarios")
    return "\n".join(lines)


def write_parquet(df: pd.DataFrame, path, meta: dict) -> None:
    """Write a table atomically with key-value metadata (``ehss`` key, JSON)."""
    from pathlib import Path

    import pyarrow as pa

    from .store import write_table_atomic

    table = pa.Table.from_pandas(df, preserve_index=False)
    md = dict(table.schema.metadata or {})
    md[b"ehss"] = json.dumps(meta, default=str).encode()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_table_atomic(path, table.replace_schema_metadata(md))
