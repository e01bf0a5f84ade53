"""The paper's Table 2 in simulation: 5 scenarios x 3 controllers, rows of a sweep spec.

``ehss table`` is the sweep of :func:`table_spec` computed in memory by the sweep's own
chunk path (:func:`ehss_jax.experiments.sweep.compute_chunk`), so its numbers equal those
of ``ehss sweep sweeps/paper_table2.toml`` bit for bit (same rows, seed, precision,
substeps, chunk and block), and the report's Table 2 and tracking figures, which read
that dataset, show the same runs.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pandas as pd

from ..model.controllers import LABELS, NAMES
from ..model.params import SENSOR_PRESETS, Setup, SimConfig, flatten
from ..model.scenarios import DESCRIPTIONS, PAPER_COLUMNS, PAPER_TABLE2, SCENARIOS
from .schema import PARAM_GROUPS
from .spec import Spec

METRIC_COLUMNS = ("ptp_mm", "mse_mm2", "rmse_mm", "me_mm", "sigma_mm", "mean_mm", "u_rms", "u_peak", "sat_frac", "du_rms",
                  "diverged")
# The shape of the table's sweep, as in sweeps/paper_table2.toml: 5 rows per controller in one
# chunk of 8 (padded), two blocks of 4; trajectories every 5 samples for the report.
CHUNK, BLOCK, RECORD_EVERY = 8, 4, 5


def table_spec(setup: Setup, config: SimConfig = SimConfig(), seed: int = 0, record_every: int = RECORD_EVERY,
               substeps: int | str | None = None, tolerance_um: float = 1.0, controllers=None, scenarios=None) -> Spec:
    """The sweep spec of Table 2 for ``setup`` (its gains, parameters and sensors) and ``config``.

    Every parameter of ``setup`` that differs from the class defaults (with the sensor
    preset that matches, if any) becomes a fixed value of the spec, as ``--set`` would.
    ``substeps``: "auto" or a count (default: ``config.substeps``). ``controllers`` and
    ``scenarios`` ([(id, Scenario)]) narrow it to some of the table's rows.
    """
    sensors = next((name for name, pr in SENSOR_PRESETS.items() if tuple(map(float, setup.sensors)) ==
                    tuple(map(float, pr))), "bench")
    base = flatten(Setup(sensors=SENSOR_PRESETS[sensors]))
    have = flatten(setup)
    fixed = {p: float(have[p]) for p in have if p.rpartition(".")[0] in PARAM_GROUPS and
             not p.startswith("scenario.") and float(have[p]) != float(base[p])}
    n = config.n_steps
    rec = record_every if record_every and n % record_every == 0 else 0
    return Spec(name="paper_table2", text="", seed=seed, precision=config.precision, duration=config.duration,
                settle=float(setup.scenario.settle), rate=config.rate,
                substeps=config.substeps if substeps is None else substeps, record_every=rec,
                tolerance_um=tolerance_um, chunk_size=CHUNK, block=BLOCK, sensors=sensors,
                controllers=list(controllers or NAMES), gains={c: setup.gains(c) for c in NAMES},
                scenarios=list(scenarios or SCENARIOS.items()), fixed=fixed,
                description="Table 2 of Enyan & Ruiz Paez (2023) in simulation, nominal plant")


def run_spec_table(spec: Spec, devices=None, trajectories: bool = False):
    """Every row of a small spec, computed in memory: (DataFrame of ids, parameters and metrics, trajectories).

    With ``trajectories``, the recorded ones as a long DataFrame as in a dataset's
    ``_trajectories/`` (None unless the spec records them or when not asked for).
    """
    from . import accuracy
    from .sweep import compute_chunk, plan_chunks, trajectory_table
    from .variations import plant_samples, shared_columns

    check = None
    if spec.substeps == "auto":
        check = accuracy.choose_substeps(spec, devices=devices)
        spec = accuracy.resolved(spec, check["substeps_by_controller"])
    samples, shared = plant_samples(spec), shared_columns(spec)
    frames, trajs = [], []
    for c in plan_chunks(spec, spec.chunk_size):
        cols, used, metrics, traj = compute_chunk(spec, c, samples, shared, devices)
        ids = {k: cols[k] for k in ("variation_id", "sample_id", "scenario_index", "controller", "scenario")}
        frames.append(pd.DataFrame({**ids, **used, **metrics}))
        if traj is not None and trajectories:
            trajs.append(trajectory_table(cols, traj, spec).to_pandas())
    df = pd.concat(frames, ignore_index=True)
    df["diverged"] = df["diverged"].astype(bool)
    df.attrs["substeps"] = spec.run_substeps
    df.attrs["substeps_by_controller"] = spec.substeps_by_controller
    if check is not None:
        df.attrs["accuracy"] = check
    return df, (pd.concat(trajs, ignore_index=True) if trajs else None)


def paper_columns(df: pd.DataFrame) -> pd.DataFrame:
    """Table 2's view of rows: scenario, description, controller, our metrics and the paper's beside them."""
    rows = []
    for _, r in df.iterrows():
        sid, ctrl = r["scenario"], r["controller"]
        row = {"scenario": sid, "description": DESCRIPTIONS.get(sid, sid), "controller": ctrl}
        row.update({c: (bool(r[c]) if c == "diverged" else float(r[c])) for c in METRIC_COLUMNS})
        paper = PAPER_TABLE2.get((sid, ctrl))
        for j, c in enumerate(PAPER_COLUMNS):
            row[f"paper_{c}"] = paper[j] if paper else np.nan
        rows.append(row)
    out = pd.DataFrame(rows)
    # scenario-major order, controllers as listed: the paper's layout
    order = {s: i for i, s in enumerate(dict.fromkeys(df["scenario"]))}
    return out.sort_values(["scenario", "controller"], key=lambda col: col.map(order) if col.name == "scenario"
                           else col.map({c: i for i, c in enumerate(NAMES)}), kind="stable").reset_index(drop=True)


def run_table(setup: Setup, config: SimConfig = SimConfig(), seed: int = 0, substeps: int | str | None = "auto",
              tolerance_um: float = 1.0):
    """Simulate every (scenario, controller) pair of Table 2.

    Noise keys are the sweep's row keys (sample 0, the scenario's index): the three
    controllers see the same noise. ``substeps``: "auto" (the default: the accuracy
    check on the table's own rows chooses) or a count (None: ``config.substeps``).

    Returns:
        (DataFrame with one row per pair, our metrics and the paper's, dict of timing,
        the substeps used and the accuracy check's summary).
    """
    import jax

    t0 = time.perf_counter()
    # one device: a row's value does not depend on where its block runs, and 15 rows do not repay
    # compiling each controller's block program once more per device
    df, _ = run_spec_table(table_spec(setup, config, seed, substeps=substeps, tolerance_um=tolerance_um), devices=jax.local_devices()[:1])
    info = {"wall_s": time.perf_counter() - t0, "substeps": df.attrs["substeps"],
            "substeps_by_controller": df.attrs["substeps_by_controller"]}
    if "accuracy" in df.attrs:
        info["accuracy"] = {k: v for k, v in df.attrs["accuracy"].items() if k != "probes"}
    return paper_columns(df), info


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
