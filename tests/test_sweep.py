"""Sweep execution: rows and schema, metadata, values against direct runs, determinism across chunk
sizes, devices and processes, resume after SIGKILL, Ctrl-C, refusal of a different dataset."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

import ehss_jax as E
import ehss_jax.model.params  # noqa: F401  (E.model.params)
from ehss_jax import cli
from ehss_jax.experiments.spec import parse_spec
from ehss_jax.experiments.variations import column_names
from ehss_jax.experiments.sweep import METRIC_COLUMNS, run_sweep

SPEC = """
name = "tiny"
seed = 5
precision = "float32"
duration = 0.6
settle = 0.1
substeps = 4
chunk_size = {chunk}
block = 2
controllers = ["pid", "bsc"]
scenarios = ["s30_050", {{ id = "far", amp = 1.0, freq = 0.5 }}]

[sampling]
design = "sobol"
n = 6

[params.plant]
m = {{ dist = "loguniform", low = 20.0, high = 300.0 }}
[params.friction]
sigma0 = {{ values = [1e4, 1e8] }}
Fs_ratio = {{ dist = "uniform", low = 1.0, high = 2.0 }}
[params.sensors]
p_noise = {{ dist = "uniform", low = 0.0, high = 2e4 }}
"""
N_ROWS = 2 * 2 * 2 * 6


def write_spec(tmp_path, chunk=8, name="spec.toml", text=SPEC):
    p = tmp_path / name
    p.write_text(text.format(chunk=chunk))
    return p


def load(path) -> pd.DataFrame:
    return pd.read_parquet(path).sort_values("variation_id").reset_index(drop=True)


def assert_same_rows(a: pd.DataFrame, b: pd.DataFrame):
    assert list(a.columns) == list(b.columns)
    assert len(a) == len(b)
    pd.testing.assert_frame_equal(a, b, check_exact=True)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted single-process dataset, chunk size 8."""
    d = tmp_path_factory.mktemp("ref")
    spec = write_spec(d)
    info = run_sweep(parse_spec(spec.read_text()), d / "out", quiet=True)
    assert info["complete"] and info["rows_simulated"] == N_ROWS
    return d / "out", load(d / "out")


def test_rows_schema_and_readers(reference):
    out, df = reference
    s = parse_spec(SPEC.format(chunk=8))
    assert len(df) == N_ROWS and df["variation_id"].tolist() == list(range(N_ROWS))
    for c in ("variation_id", "sample_id", "controller", "scenario", *column_names(s), *METRIC_COLUMNS):
        assert c in df.columns, c
    assert df["diverged"].dtype == bool and pd.api.types.is_string_dtype(df["controller"])
    assert set(df["controller"]) == {"pid", "bsc"} and set(df["scenario"]) == {"s30_050", "far"}
    # parts: one per chunk, atomic names only, readable by pyarrow datasets
    parts = sorted(p.name for p in out.iterdir() if p.suffix == ".parquet")
    assert parts == [f"part-{i:06d}.parquet" for i in range(N_ROWS // 8)]
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    assert ds.dataset(out, format="parquet").count_rows() == N_ROWS
    manifest = json.loads((out / "_manifest.json").read_text())
    assert manifest["complete"] and manifest["rows_present"] == N_ROWS



def test_duckdb_and_polars_open_the_dataset_as_it_is(reference):
    """The promise is that DuckDB and polars read a dataset directory with no conversion: the
    same rows, values and types as pandas (both are dev dependencies, so this never skips)."""
    import duckdb
    import polars as pl

    out, df = reference
    glob = f"{out}/*.parquet"
    con = duckdb.connect()
    assert con.execute(f"select count(*) from read_parquet('{glob}')").fetchall() == [(N_ROWS,)]
    got = con.execute(f"select variation_id, controller, diverged, rmse_mm from read_parquet('{glob}') "
                      "order by variation_id").df()
    assert got["variation_id"].tolist() == df["variation_id"].tolist()
    assert got["controller"].tolist() == df["controller"].tolist()
    assert got["diverged"].tolist() == df["diverged"].tolist()
    np.testing.assert_array_equal(got["rmse_mm"].to_numpy(), df["rmse_mm"].to_numpy())
    per = dict(con.execute(f"select controller, count(*) from read_parquet('{glob}') group by controller").fetchall())
    assert per == {"pid": N_ROWS // 2, "bsc": N_ROWS // 2}

    for frame in (pl.read_parquet(glob), pl.scan_parquet(glob).collect()):
        frame = frame.sort("variation_id")
        assert frame.height == N_ROWS and frame.columns == list(df.columns)
        assert frame.schema["diverged"] == pl.Boolean and frame.schema["controller"] == pl.String
        np.testing.assert_array_equal(frame["rmse_mm"].to_numpy(), df["rmse_mm"].to_numpy())
        assert frame["scenario"].to_list() == df["scenario"].tolist()


def test_summary_reports_the_chatter_percentile(reference):
    """The summary's p95 du_rms per controller, against the rows read back by pyarrow alone
    (diverged rows left out, as for the RMSE)."""
    from ehss_jax.experiments.sweep import summarize

    out, _ = reference
    tab = ds.dataset(out, format="parquet").to_table(columns=["controller", "du_rms", "diverged"]).to_pydict()
    for r in summarize(out, 0.05):
        v = np.array([d for c, d, dv in zip(tab["controller"], tab["du_rms"], tab["diverged"])
                      if c == r["controller"] and not dv], dtype=float)
        assert len(v) and np.all(v > 0)
        assert r["p95_du_rms"] == pytest.approx(np.quantile(v, 0.95), rel=1e-12)


def test_metadata(reference):
    out, _ = reference
    meta = json.loads(pq.read_schema(out / "part-000000.parquet").metadata[b"ehss"])
    for k in ("schema_version", "spec", "spec_hash", "ehss_jax", "jax", "precision", "device_count",
              "process_count", "seed"):
        assert k in meta, k
    assert meta["precision"] == "float32" and meta["seed"] == 5 and meta["jax"] == jax.__version__
    assert 'name = "tiny"' in meta["spec"]
    assert meta["spec_hash"] == parse_spec(SPEC.format(chunk=8)).hash


def test_values_match_direct_simulation_and_divergence_is_flagged(tmp_path, reference):
    """A row's metrics equal a direct run built from the row's own parameter columns.

    In float64: in float32 a vmapped block and a single run round differently and the 1 um
    quantiser can turn that into a visible difference; in float64 it cannot.
    """
    _, df32 = reference
    assert df32.loc[df32.scenario == "far", "diverged"].all()  # a 1 m amplitude drives the piston out of its stroke
    assert df32.loc[df32.scenario == "far", "rmse_mm"].isna().all()
    assert not df32.loc[df32.scenario == "s30_050", "diverged"].any()
    run_sweep(parse_spec(SPEC.format(chunk=8), overrides={"precision": "float64"}), tmp_path / "f64", quiet=True)
    df = load(tmp_path / "f64")
    cfg = E.SimConfig(duration=0.6, substeps=4, precision="float64")
    for i in (0, 5, 13, 29, 40):
        r = df.iloc[i]
        setup = E.paper()
        for path in (p for p in df.columns if "." in p and p != "friction.Fs_ratio"):
            group = path.split(".")[0]
            if group in ("pid", "bsc", "wfc") and group != r["controller"]:
                continue
            setup = E.model.params.replace_path(setup, path, float(r[path]))
        key = jax.random.fold_in(jax.random.fold_in(jax.random.key(5), int(r["sample_id"])), int(r["scenario_index"]))
        m = E.simulate_jit(r["controller"], setup.gains(r["controller"]), setup.params, setup.scenario, key, cfg,
                           setup.model).metrics
        assert bool(m.diverged) == r["diverged"]
        if not r["diverged"]:
            np.testing.assert_allclose(float(m.rmse_mm), r["rmse_mm"], rtol=1e-9)
            np.testing.assert_allclose(float(m.u_peak), r["u_peak"], rtol=1e-9)
    # float32 and float64 sweeps agree where the loop is well conditioned
    ok = ~df["diverged"]
    np.testing.assert_allclose(df32.loc[ok, "rmse_mm"], df.loc[ok, "rmse_mm"], rtol=0.05)


def test_same_values_whatever_the_chunk_size(tmp_path, reference):
    _, ref = reference
    spec = parse_spec(SPEC.format(chunk=10))  # 24 rows per controller: chunks 10, 10, 4 (padded)
    run_sweep(spec, tmp_path / "c10", quiet=True)
    assert_same_rows(load(tmp_path / "c10"), ref)


def test_the_listed_scenarios_reach_each_block_as_one_value_with_the_rows_unchanged():
    """Where no block spans two scenarios, the sweep passes the scenario's fields as one value per
    block; the rows are those of the same blocks run with every field a column per row."""
    from ehss_jax.experiments import sweep as S
    from ehss_jax.experiments.variations import block_shared_columns, plant_samples, shared_columns
    from ehss_jax.simulate import run_blocks

    spec = parse_spec(SPEC.format(chunk=8))  # 12 plants per scenario, blocks of 2
    assert "scenario.amp" in block_shared_columns(spec)
    assert "scenario.freq" in shared_columns(spec)  # both scenarios at 0.5 Hz: one value for all rows
    assert not any(c.startswith(("plant.", "friction.")) for c in block_shared_columns(spec))
    # a block of 8 rows would straddle the two scenarios (rows 8..15 hold plants 8..11 of each)
    assert block_shared_columns(parse_spec(SPEC.format(chunk=8).replace("block = 2", "block = 8"))) == set()
    varied = parse_spec(SPEC.format(chunk=8)
                        + '[params.scenario]\nfreq = { dist = "uniform", low = 0.2, high = 0.5 }\n')
    assert "scenario.freq" not in block_shared_columns(varied) and "scenario.amp" in block_shared_columns(varied)

    samples, shared = plant_samples(spec), shared_columns(spec)
    chunk = S.plan_chunks(spec, spec.chunk_size)[1]  # rows 8..15: the second scenario begins at 12
    cols, _, batch, uniform, ids = S._chunk_inputs(spec, chunk, samples, shared)
    assert uniform[2].amp and not uniform[1].plant.m
    assert ids[1].tolist() == [0, 0, 0, 0, 1, 1, 1, 1]
    cfg = spec.sweep_config("pid")
    per_block = run_blocks("pid", cfg, batch, *ids, spec.seed, spec.block, uniform=uniform).metrics
    per_row = run_blocks("pid", cfg, batch, *ids, spec.seed, spec.block).metrics
    for a, b in zip(per_block, per_row):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(per_row.rmse_mm[:4], per_row.rmse_mm[4:])  # the two scenarios do differ
    # a column that is not one value within a block is refused, not silently taken from its first row
    with pytest.raises(ValueError, match="varies within the block of rows"):
        run_blocks("pid", cfg, batch, *ids, spec.seed, 8, uniform=uniform)


def test_a_block_that_straddles_scenarios_is_noted(capsys):
    from ehss_jax.experiments.sweep import check_fit

    check_fit(parse_spec(SPEC.format(chunk=8)), 2)  # 12 plants per scenario, blocks of 2
    assert "does not divide" not in capsys.readouterr().err
    check_fit(parse_spec(SPEC.format(chunk=8).replace("block = 2", "block = 8")), 2)
    err = capsys.readouterr().err
    assert "note: block 8 does not divide the 12 plants of each scenario" in err and "scenario.amp" in err
    one = SPEC.format(chunk=8).replace('scenarios = ["s30_050", { id = "far", amp = 1.0, freq = 0.5 }]',
                                       'scenarios = ["s30_050"]')
    assert one != SPEC.format(chunk=8)
    check_fit(parse_spec(one.replace("block = 2", "block = 8")), 2)  # one scenario: shared by every row
    assert "does not divide" not in capsys.readouterr().err


def test_block_flag_overrides_the_spec_and_is_checked(tmp_path, capsys, reference):
    _, ref = reference
    spec = write_spec(tmp_path)
    out = tmp_path / "b4"
    assert cli.main(["sweep", str(spec), "--out", str(out), "--quiet", "--block", "4"]) == 0
    meta = json.loads(pq.read_schema(out / "part-000000.parquet").metadata[b"ehss"])
    assert meta["block"] == 4  # the spec says 2
    got = load(out)
    assert list(got.columns) == list(ref.columns) and len(got) == len(ref)
    # another vector shape may round differently, nothing more
    np.testing.assert_allclose(got["rmse_mm"], ref["rmse_mm"], rtol=1e-4)
    for bad, field in ((["--block", "3"], "chunk_size = 8 does not fit block = 3"),
                       (["--block", "0"], "block"), (["--block", "16", "--chunk-size", "8"], "block = 16")):
        bad_out = tmp_path / f"bad{bad[1]}"
        assert cli.main(["sweep", str(spec), "--out", str(bad_out), "--quiet", *bad]) == 2
        assert field in capsys.readouterr().err
        assert not bad_out.exists()  # refused before anything is written
    # the block is part of the dataset's identity: a resume with another one is refused
    assert cli.main(["sweep", str(spec), "--out", str(out), "--quiet"]) == 2
    assert "holds a different dataset" in capsys.readouterr().err


def test_block_programs_are_compiled_ahead_on_a_helper_thread(tmp_path, monkeypatch, reference):
    """With two cores or more, each controller's block program is handed to the helper thread
    (``ehss_jax._ahead.Ahead``) before the sweep needs it; with one, nothing runs beside the
    sweep. Either way the rows are the same."""
    import sys
    import threading

    from ehss_jax.simulate import compile_ahead

    _, ref = reference
    calls = []

    def spy(*a, **k):
        calls.append((threading.current_thread().name, a[0]))
        return compile_ahead(*a, **k)

    monkeypatch.setattr(sys.modules["ehss_jax.simulate"], "compile_ahead", spy)
    for cores, out in ((2, "two"), (1, "one")):
        calls.clear()
        monkeypatch.setattr("ehss_jax._platform.usable_cores", lambda cores=cores: cores)
        run_sweep(parse_spec(SPEC.format(chunk=8)), tmp_path / out, quiet=True)
        assert_same_rows(load(tmp_path / out), ref)
        if cores == 2:
            assert sorted(calls) == [("ehss-compile-ahead", "bsc"), ("ehss-compile-ahead", "pid")]
        else:
            assert calls == []
        assert not any(t.name == "ehss-compile-ahead" for t in threading.enumerate())  # none outlives it


def test_resume_skips_finished_chunks(tmp_path, reference):
    _, ref = reference
    spec = parse_spec(SPEC.format(chunk=8))
    out = tmp_path / "out"
    run_sweep(spec, out, quiet=True)
    (out / "part-000002.parquet").unlink()
    (out / "part-000004.parquet").unlink()
    info = run_sweep(spec, out, quiet=True)
    assert info["rows_simulated"] == 16 and info["rows_skipped"] == N_ROWS - 16 and info["complete"]
    assert_same_rows(load(out), ref)


def test_different_spec_is_refused_unless_overwrite(tmp_path, capsys):
    a = write_spec(tmp_path, name="a.toml")
    b = write_spec(tmp_path, name="b.toml", text=SPEC.replace("seed = 5", "seed = 6"))
    out = tmp_path / "out"
    assert cli.main(["sweep", str(a), "--out", str(out), "--quiet"]) == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert cli.main(["sweep", str(b), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "holds a different dataset" in err and "--overwrite" in err
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before  # untouched
    assert cli.main(["sweep", str(a), "--out", str(out), "--quiet", "--chunk-size", "4"]) == 2
    assert "chunk_size" in capsys.readouterr().err
    assert cli.main(["sweep", str(b), "--out", str(out), "--quiet", "--overwrite"]) == 0
    meta = json.loads(pq.read_schema(out / "part-000000.parquet").metadata[b"ehss"])
    assert meta["seed"] == 6


@pytest.mark.parametrize("written_by", [1, None])  # None: an identity from before the field existed
def test_dataset_of_another_engine_revision_is_refused_before_any_work(tmp_path, capsys, monkeypatch, written_by):
    from ehss_jax.experiments import accuracy, sweep
    from ehss_jax.simulate import ENGINE_REVISION

    a = write_spec(tmp_path, name="a.toml", text=SPEC.replace("substeps = 4", 'substeps = "auto"'))
    out = tmp_path / "out"
    assert cli.main(["sweep", str(a), "--out", str(out), "--quiet"]) == 0
    ident = json.loads((out / "_dataset.json").read_text())
    assert ident["engine_revision"] == ENGINE_REVISION
    if written_by is None:
        del ident["engine_revision"]
    else:
        ident["engine_revision"] = written_by
    (out / "_dataset.json").write_text(json.dumps(ident))
    (out / "part-000001.parquet").unlink()  # a resume would simulate this chunk with today's engine
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}

    def no_work(*a, **k):
        raise AssertionError("the refusal must come before the accuracy check and the simulation")
    monkeypatch.setattr(accuracy, "choose_substeps", no_work)
    monkeypatch.setattr(sweep, "dispatch_blocks", no_work)
    assert cli.main(["sweep", str(a), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"engine revision 1, this ehss_jax is revision {ENGINE_REVISION}" in err and "--overwrite" in err
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before  # nothing written
    monkeypatch.undo()
    assert cli.main(["sweep", str(a), "--out", str(out), "--quiet", "--overwrite"]) == 0
    assert json.loads((out / "_dataset.json").read_text())["engine_revision"] == ENGINE_REVISION


def _devices_env(n: int) -> dict:
    """XLA_FLAGS of this process (ehss_jax's CPU defaults included) with n host devices."""
    flags = re.sub(r"--xla_force_host_platform_device_count=\d+", "", os.environ.get("XLA_FLAGS", ""))
    return {"XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count={n}".strip()}


def _ehss(*args, env=None, **kw):
    exe = Path(sys.executable).with_name("ehss")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "ehss_jax.cli"]
    full_env = {**os.environ, **(env or {})}
    return subprocess.Popen(cmd + list(args), env=full_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kw)


SLOW_SPEC = SPEC.replace("duration = 0.6", "duration = 1.5").replace("n = 6", "n = 24")


@pytest.mark.slow  # three ehss processes, two of them killed: about 40 s
def test_sigkill_then_resume_gives_the_uninterrupted_rows(tmp_path):
    spec = write_spec(tmp_path, chunk=8, text=SLOW_SPEC.replace("n = 24", "n = 12"))  # 12 parts: kills at 1 and 3
    clean = tmp_path / "clean"  # in this process: rows do not depend on the process (test_device_count_...)
    run_sweep(parse_spec(spec.read_text()), clean, quiet=True)
    killed = tmp_path / "killed"
    for delay_parts in (1, 3):  # kill twice, at different points
        p = _ehss("sweep", str(spec), "--out", str(killed), "--quiet")
        deadline = time.time() + 300
        while time.time() < deadline:
            have = len(list(killed.glob("part-*.parquet"))) if killed.exists() else 0
            if have >= delay_parts or p.poll() is not None:
                break
            time.sleep(0.05)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=60)
    p = _ehss("sweep", str(spec), "--out", str(killed), "--quiet")
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    assert "already present" in out
    assert not list(killed.glob(".*.tmp"))
    assert_same_rows(load(killed), load(clean))


@pytest.mark.slow  # an ehss process interrupted (as the killed ones above): about 13 s
def test_ctrl_c_finishes_the_chunk_and_exits_cleanly(tmp_path):
    spec = write_spec(tmp_path, chunk=8, text=SLOW_SPEC)
    out = tmp_path / "out"
    p = _ehss("sweep", str(spec), "--out", str(out), "--quiet")
    deadline = time.time() + 300
    while time.time() < deadline and not (out.exists() and list(out.glob("part-*.parquet"))):
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 130, err
    assert "rerun the same command to resume" in err
    n_parts = len(list(out.glob("part-*.parquet")))
    assert 1 <= n_parts < 12
    manifest = json.loads((out / "_manifest.json").read_text())
    assert manifest["complete"] is False and len(manifest["parts"]) == n_parts


def test_device_count_does_not_change_rows(tmp_path, reference):
    _, ref = reference  # computed in this process, on jax.local_devices()
    other = 1 if len(jax.local_devices()) > 1 else 2
    spec = write_spec(tmp_path, chunk=8)
    p = _ehss("sweep", str(spec), "--out", str(tmp_path / "d2"), "--quiet",
              env=_devices_env(other))
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    meta = json.loads(pq.read_schema(tmp_path / "d2" / "part-000000.parquet").metadata[b"ehss"])
    assert meta["device_count"] == other != len(jax.local_devices())
    assert_same_rows(load(tmp_path / "d2"), ref)
    # a chunk that does not split into whole blocks is refused before anything runs
    p = _ehss("sweep", str(write_spec(tmp_path, chunk=7, name="odd.toml")), "--out", str(tmp_path / "odd"),
              env=_devices_env(2))
    _, err = p.communicate(timeout=300)
    assert p.returncode == 2 and "multiple of 2" in err and not (tmp_path / "odd").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # two ehss processes under jax.distributed: about 25 s
def test_two_processes_with_jax_distributed_equal_one(tmp_path, reference):
    _, ref = reference
    spec = write_spec(tmp_path, chunk=8)
    out = tmp_path / "mp"
    out.mkdir()
    port = _free_port()
    procs = [_ehss("sweep", str(spec), "--out", str(out), "--quiet", "--coordinator", f"127.0.0.1:{port}",
                   "--num-processes", "2", "--process-id", str(i)) for i in range(2)]
    results = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, results):
        assert p.returncode == 0, err
    metas = {json.loads(pq.read_schema(f).metadata[b"ehss"])["process_count"] for f in out.glob("part-*.parquet")}
    assert metas == {2}
    assert_same_rows(load(out), ref)
    assert json.loads((out / "_manifest.json").read_text())["complete"]


def test_the_next_chunk_is_dispatched_before_this_one_is_gathered(tmp_path, monkeypatch, reference):
    """The devices compute the next chunk while the host writes this one: every chunk but the
    first is started before its predecessor is finished, and the rows are unchanged."""
    from ehss_jax.experiments import sweep as S

    _, ref = reference
    events = []
    start, finish = S.start_chunk, S.finish_chunk

    def spy_start(spec, chunk, *a, **k):
        events.append(("start", chunk.index))
        return start(spec, chunk, *a, **k)

    def spy_finish(spec, started):
        events.append(("finish", started.chunk.index))
        return finish(spec, started)

    monkeypatch.setattr(S, "start_chunk", spy_start)
    monkeypatch.setattr(S, "finish_chunk", spy_finish)
    run_sweep(parse_spec(SPEC.format(chunk=8)), tmp_path / "out", quiet=True)
    n = N_ROWS // 8
    assert sorted(events) == sorted([("start", i) for i in range(n)] + [("finish", i) for i in range(n)])
    for i in range(1, n):
        assert events.index(("start", i)) < events.index(("finish", i - 1))
    assert [i for e, i in events if e == "finish"] == list(range(n))
    assert_same_rows(load(tmp_path / "out"), ref)


def test_one_compile_per_controller_for_all_chunks_and_devices(tmp_path):
    from ehss_jax import _retarget

    spec = parse_spec(SPEC.format(chunk=4).replace("duration = 0.6", "duration = 0.25"))  # a config of its own
    before = dict(_retarget.STATS)
    info = run_sweep(spec, tmp_path / "out", quiet=True)
    assert info["chunks"] == 12 and info["complete"]
    # pid and bsc, each compiled once for all 6 chunks, on the first device; every other local
    # device runs the same executable, loaded (a recompile per chunk or device would count more)
    n_dev = len(jax.local_devices())
    assert _retarget.STATS["compiled"] - before["compiled"] == 2
    assert _retarget.STATS["loaded"] - before["loaded"] == 2 * (n_dev - 1)
    assert _retarget.STATS["load_failed"] == before["load_failed"]