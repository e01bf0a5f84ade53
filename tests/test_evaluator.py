"""One row-key function and one batched evaluator: the table, the sweep and the report show the same runs.

``ehss table`` and ``ehss sweep sweeps/paper_table2.toml`` must give the same numbers bit for bit
for the same rows, seed, precision and substeps, and the report's Table 2 and tracking
figures must be those rows, read from the dataset rather than simulated again.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from ehss_jax import cli
from ehss_jax.experiments.gains import paper
from ehss_jax.experiments.spec import load_spec
from ehss_jax.experiments.store import read_trajectories
from ehss_jax.experiments.sweep import run_sweep
from ehss_jax.experiments.table import table_spec
from ehss_jax.report import build_report
from ehss_jax.simulate import row_key

ROOT = Path(__file__).resolve().parents[1]
METRICS = ("ptp_mm", "mse_mm2", "rmse_mm", "me_mm", "sigma_mm", "mean_mm", "u_rms", "u_peak", "sat_frac")


def test_row_key_is_the_documented_fold_in():
    k = row_key(7, 123, 4)
    ref = jax.random.fold_in(jax.random.fold_in(jax.random.key(7), 123), 4)
    assert np.array_equal(jax.random.key_data(k), jax.random.key_data(ref))
    assert not np.array_equal(jax.random.key_data(row_key(7, 123, 3)), jax.random.key_data(k))


def test_shipped_table_spec_is_the_table():
    """sweeps/paper_table2.toml is exactly the table's spec: the same identity, hence the same rows."""
    assert load_spec(ROOT / "sweeps" / "paper_table2.toml").hash == table_spec(paper(), substeps="auto").hash


@pytest.fixture(scope="module")
def table_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("t2")
    assert cli.main(["table", "--duration", "2", "--out", str(d / "table.parquet")]) == 0  # substeps auto
    chosen = json.loads(pq.read_schema(d / "table.parquet").metadata[b"ehss"])["substeps_by_controller"]
    # the sweep at the counts the table's check chose (the same check on the same rows; run once)
    spec = load_spec(ROOT / "sweeps" / "paper_table2.toml", overrides={"duration": 2.0, "substeps": chosen})
    run_sweep(spec, d / "paper_table2", quiet=True)
    build_report([d / "paper_table2"], d / "report")
    return d


def test_table_and_sweep_agree_bit_for_bit(table_runs):
    d = table_runs
    ds = pd.read_parquet(d / "paper_table2").set_index(["scenario", "controller"]).sort_index()
    tb = pd.read_parquet(d / "table.parquet").set_index(["scenario", "controller"]).sort_index()
    assert len(ds) == len(tb) == 15 and list(ds.index) == list(tb.index)
    for c in METRICS:
        a, b = ds[c].to_numpy(), tb[c].to_numpy()
        assert np.array_equal(a, b, equal_nan=True), (c, np.nanmax(np.abs(a - b)))
    assert np.array_equal(ds["diverged"].to_numpy(), tb["diverged"].to_numpy())


def test_report_shows_the_dataset_rows_and_their_trajectories(table_runs):
    d = table_runs
    ds = pd.read_parquet(d / "paper_table2").set_index(["scenario", "controller"]).sort_index()
    rep = pd.read_parquet(d / "report" / "table2_paper_table2.parquet").set_index(["scenario", "controller"])
    rep = rep.sort_index()
    for c in METRICS:
        assert np.array_equal(rep[c].to_numpy(), ds[c].to_numpy(), equal_nan=True), c
    html = (d / "report" / "index.html").read_text()
    for sid in ds.index.get_level_values(0).unique():
        assert (d / "report" / f"tracking_paper_table2_{sid}.png").is_file()
    assert "Table 2 in simulation" in html and "Tracking and error over time" in html
    # the recorded trajectories are the tabulated runs: their error after the settling window,
    # decimated, reproduces each row's RMSE and mean to the decimation's accuracy
    tr = read_trajectories(d / "paper_table2")
    assert set(tr["variation_id"]) == set(pd.read_parquet(d / "paper_table2")["variation_id"])
    for (sid, ctrl), g in tr.groupby(["scenario", "controller"]):
        g = g[g["t"] >= 1.0]
        np.testing.assert_allclose(g["x1d"] - g["y"], g["e"], rtol=0, atol=1e-15)
        rmse = 1e3 * np.sqrt(np.mean(g["e"] ** 2))
        assert rmse == pytest.approx(ds.loc[(sid, ctrl), "rmse_mm"], rel=0.05), (sid, ctrl)


def test_simulate_uses_the_row_key(table_runs, capsys):
    """``ehss simulate`` draws a row's noise: with bench sensors it reproduces the table row's metrics
    closely (the same noise; only the vector shape of the compiled program differs)."""
    import json

    ds = pd.read_parquet(table_runs / "paper_table2")
    row = ds[(ds.controller == "bsc") & (ds.scenario == "s30_050")].iloc[0]
    # the rows' count (the table's accuracy check ran on all 15; simulate's own would run on this one)
    n = json.loads(pq.read_schema(table_runs / "table.parquet").metadata[b"ehss"])["substeps_by_controller"]["bsc"]
    assert cli.main(["simulate", "--controller", "bsc", "--scenario", "s30_050", "--duration", "2",
                     "--substeps", str(n)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["rmse_mm"] == pytest.approx(row["rmse_mm"], rel=1e-6)
    assert cli.main(["simulate", "--controller", "bsc", "--scenario", "s30_050", "--duration", "2",
                     "--seed", "1"]) == 0
    other = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert other["rmse_mm"] != out["rmse_mm"]  # and the seed does change the noise
