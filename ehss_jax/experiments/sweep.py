"""Chunked, sharded, resumable execution of a sweep spec into a Parquet dataset.

Execution model:

* The variation table (:mod:`ehss_jax.experiments.variations`) is cut into chunks of ``chunk_size`` rows,
  each chunk within one controller (the controller is static in the compiled
  program). The last chunk of each controller is padded to the full size by repeating
  its last row, so one program per (controller, precision, chunk shape) is compiled
  once and reused; padding rows are dropped before writing.
* A chunk is cut into fixed-shape blocks placed round-robin on all local devices and
  run by the engine's one block program (:func:`ehss_jax.simulate.run_blocks`; see
  :func:`ehss_jax.simulate.block_program` for why blocks are placed rather than one
  program partitioned).
* With several processes (``jax.distributed``), process ``i`` owns the chunks whose
  index is ``i`` modulo the process count and writes their part files; the union of
  every process's parts is the single-process dataset.
* Each row's noise key is :func:`ehss_jax.simulate.row_key` of its (seed, sample_id,
  scenario_index): never its chunk, device or process.
* With ``record_every``, a chunk's trajectories go to ``_trajectories/`` before its part.
* One chunk runs ahead: the next chunk's blocks are dispatched before this chunk's results
  are gathered and written (:func:`start_chunk`), so the devices do not wait while the host
  writes a part.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np
import pyarrow as pa

from .._version import __version__
from . import accuracy, store
from ..model.metrics import Metrics
from ..simulate import ENGINE_REVISION, TRAJ_FIELDS, dispatch_blocks, gather
from .spec import SCHEMA_VERSION, Spec, substeps_text
from .variations import (block_shared_columns, column_names, listed_scenario_columns, plant_samples, rows,
                         setup_from_columns, shared_columns)

METRIC_COLUMNS = tuple(Metrics._fields)
ID_COLUMNS = ("variation_id", "sample_id", "scenario_index", "controller", "scenario", "map")


@dataclass
class Chunk:
    index: int
    controller: str
    start: int  # global row range [start, stop)
    stop: int


def plan_chunks(spec: Spec, chunk_size: int) -> list[Chunk]:
    """Chunks in global order; none spans two controllers."""
    out, per = [], spec.rows_per_controller
    for ci, ctrl in enumerate(spec.controllers):
        for s in range(0, per, chunk_size):
            out.append(Chunk(len(out), ctrl, ci * per + s, ci * per + min(per, s + chunk_size)))
    return out


def default_out_dir(spec: Spec) -> Path:
    return Path(spec.out) if spec.out else Path("results") / spec.name


def identity(spec: Spec, chunk_size: int) -> dict:
    return {
        "schema_version": SCHEMA_VERSION, "name": spec.name, "spec_hash": spec.hash, "chunk_size": chunk_size,
        "engine_revision": ENGINE_REVISION, "n_rows": spec.n_rows, "n_chunks": len(plan_chunks(spec, chunk_size)),
        "spec": spec.text,
        "grid_blocks": [{"map": name, "axes": [{"param": p, "kind": k, "n": len(v), "min": float(v.min()),
                                                "max": float(v.max())} for p, k, v in g]} for name, g in spec.blocks],
        "distributions": [{"param": p, "dist": d.kind, **d.args} for p, d in spec.dists],
        "design": spec.design, "n_samples": spec.n_samples, "controllers": spec.controllers,
        "scenarios": [sid for sid, _ in spec.scenarios], "rmse_spec_mm": spec.rmse_spec_mm,
    }


def compute_chunk(spec: Spec, chunk: Chunk, samples: np.ndarray, shared: set, devices=None):
    """Simulate one chunk of the variation table: the path every spec-driven entry point takes.

    Returns:
        (cols, used, metrics, trajectory): the chunk's columns (:func:`rows`), the parameter
        values the runs used (cast to the run precision), the metrics (numpy, padding
        dropped) and the recorded trajectories ``(rows, points, len(TRAJ_FIELDS))`` or None.
    """
    return finish_chunk(spec, start_chunk(spec, chunk, samples, shared, devices))


@dataclass
class _Started:
    chunk: Chunk
    cols: dict
    used: dict
    runs: list  # simulate.dispatch_blocks' results, still being computed
    twin: list | None
    t_start: float


def start_chunk(spec: Spec, chunk: Chunk, samples: np.ndarray, shared: set, devices=None) -> _Started:
    """:func:`compute_chunk` up to the dispatch of its blocks (:func:`finish_chunk` waits for them).

    The sweep starts the next chunk before it finishes this one, so that the devices compute
    while the host builds and writes this chunk's part (and the next chunk's inputs): done one
    after the other, the default sweep's simulation left the two cores idle for 6 to 9
    core-seconds (benchmarks/RESULTS.md, session 45).
    """
    t_start = time.perf_counter()
    cols, used, batch, uniform, ids = _chunk_inputs(spec, chunk, samples, shared)
    runs = dispatch_blocks(chunk.controller, spec.sweep_config(chunk.controller), batch, *ids, spec.seed, spec.block,
                           devices, uniform=uniform)
    twin = None
    if spec.conditioning:
        # the same rows at one substep more: the same compiled program (the count is a runtime
        # value), with a persistent perturbation of the dynamics far below the accuracy certified
        twin = dispatch_blocks(chunk.controller, accuracy.resolved(spec, spec.substeps_for(chunk.controller) + 1)
                               .sweep_config()._replace(record_every=0), batch, *ids, spec.seed, spec.block, devices,
                               uniform=uniform)
    return _Started(chunk, cols, used, runs, twin, t_start)


def finish_chunk(spec: Spec, started: _Started):
    """The results of a :func:`start_chunk`: what :func:`compute_chunk` returns."""
    n_real = started.chunk.stop - started.chunk.start
    res = gather(started.runs)
    metrics = {k: v[:n_real] for k, v in res.metrics._asdict().items()}
    if started.twin is not None:
        twin = gather(started.twin).metrics
        metrics.update(conditioning_columns(metrics, {k: v[:n_real] for k, v in twin._asdict().items()}))
    traj = None if res.trajectory is None else res.trajectory[:n_real]
    return started.cols, {k: v[:n_real] for k, v in started.used.items()}, metrics, traj


def _chunk_inputs(spec: Spec, chunk: Chunk, samples: np.ndarray, shared: set):
    """(cols, used, batch, uniform, ids) of a chunk: its columns, the values the runs use, the
    runs' batch, which of the batch's columns are one value per block (``run_blocks``'
    ``uniform``, from :func:`block_shared_columns`), and the padded int32 (sample_ids,
    scenario_ids) that seed each row's noise."""
    cols = rows(spec, chunk.start, chunk.stop, samples)
    dtype = np.float64 if spec.precision == "float64" else np.float32
    params = {k: _pad(v, spec.chunk_size) for k, v in cols.items() if k not in ID_COLUMNS}
    used = {k: v.astype(dtype) for k, v in params.items()}
    setup = setup_from_columns({k: v[0] if k in shared else v for k, v in used.items()}, chunk.controller)
    per_block = block_shared_columns(spec)
    flags = setup_from_columns({k: k in per_block for k in used}, chunk.controller)

    def batch_of(s):
        return (s.gains(chunk.controller), s.params, s.scenario, s.model)

    ids = (_pad(cols["sample_id"], spec.chunk_size).astype(np.int32),
           _pad(cols["scenario_index"], spec.chunk_size).astype(np.int32))
    return cols, used, batch_of(setup), batch_of(flags), ids


@contextlib.contextmanager
def _compiling_ahead(spec: Spec, chunks, devices):
    """While the block runs, a helper thread (:class:`ehss_jax._ahead.Ahead`) compiles, in the
    order a sweep needs them, the accuracy check's probe programs after the first
    controller's and each controller's block program (for ``chunks``, those still to run).

    The main thread takes each executable when it is ready, or compiles it itself if the helper
    has not started it. On leaving (an error included) the helper stops after the compile it is
    in, so no compile outlives the sweep."""
    from .._ahead import Ahead
    from ..simulate import compile_ahead

    if not chunks:
        yield
        return
    with Ahead("ehss-compile-ahead") as ahead:
        if ahead.active:
            first = {}
            for c in chunks:
                first.setdefault(c.controller, c)
            samples, shared = plant_samples(spec), shared_columns(spec)
            run = accuracy.resolved(spec, 1)  # any count: it is a runtime value of the programs

            def block_program(ctrl, c):
                _, _, batch, uniform, ids = _chunk_inputs(run, c, samples, shared)
                compile_ahead(ctrl, run.sweep_config(ctrl), batch, *ids, spec.seed, spec.block, devices,
                              uniform=uniform)

            if spec.substeps == "auto":
                ahead.submit(accuracy.compile_probes_ahead, spec, spec.controllers[1:], None, devices, ahead.stop)
            for ctrl, c in first.items():
                ahead.submit(block_program, ctrl, c)
        yield


CONDITION_COLUMNS = ("rmse_spread_mm", "ill_conditioned")
# the 1 % is the accuracy check's too: it refuses a count no reference judged by the same share
CONDITION_ATOL_MM, CONDITION_RTOL = 1e-3, accuracy.GROSS_RTOL


def conditioning_columns(metrics: dict, twin: dict) -> dict:
    """``rmse_spread_mm`` and ``ill_conditioned`` of rows from their metrics and their twin's (one substep more).

    A row is ill-conditioned when the twin's RMSE differs from its own by more than
    max(1 um, 1 %), or when only one of the two diverged: such a row's metrics depend on
    perturbations far below the certified accuracy (an oscillating or near-unstable loop,
    or, under bench sensors, the quantiser turning a rounding difference into another
    noise draw), so they are not to be trusted at any step.
    """
    a, b = metrics["rmse_mm"].astype(np.float64), twin["rmse_mm"].astype(np.float64)
    spread = np.abs(a - b)
    one_diverged = metrics["diverged"].astype(bool) != twin["diverged"].astype(bool)
    both = metrics["diverged"].astype(bool) & twin["diverged"].astype(bool)
    ill = one_diverged | (~both & (spread > np.maximum(CONDITION_ATOL_MM, CONDITION_RTOL * np.abs(a))))
    return {"rmse_spread_mm": np.where(both | one_diverged, np.nan, spread), "ill_conditioned": ill}


def check_fit(spec: Spec, n_devices: int) -> None:
    """A chunk's host-side columns must fit comfortably in memory.

    Raises:
        ValueError: naming chunk_size, its estimated footprint and the memory available.
    """
    # parameter and metric columns, float64, about four live copies per chunk (columns, cast,
    # blocks, table), and two chunks in flight (one is dispatched ahead: start_chunk)
    need = spec.chunk_size * (len(column_names(spec)) + len(METRIC_COLUMNS) + 8) * 8 * 4 * 2
    if spec.record_every:  # trajectories: the program's output, the numpy copy and the long table,
        # and the next chunk's output
        need += spec.chunk_size * (spec.n_steps // spec.record_every) * (len(TRAJ_FIELDS) + 3) * 8 * 4
    try:
        avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return
    if need > avail // 2:
        raise ValueError(f"chunk_size = {spec.chunk_size} does not fit in memory: a chunk needs about "
                         f"{need / 2**30:.1f} GiB, {avail / 2**30:.1f} GiB are free; use a smaller chunk_size")
    if spec.chunk_size < spec.block * n_devices:
        print(f"note: chunk_size {spec.chunk_size} holds fewer blocks than the {n_devices} devices; some stay idle",
              file=sys.stderr)
    listed = listed_scenario_columns(spec)
    if listed and spec.n_plants >= spec.block and not block_shared_columns(spec):  # (fewer plants: a small sweep)
        print(f"note: block {spec.block} does not divide the {spec.n_plants} plants of each scenario, so every row "
              f"carries its scenario ({', '.join(sorted(listed))}); with a plant count that block divides, each block "
              "gets it as one value (w/FC about 1.5x faster: benchmarks/bench_blocks.py)", file=sys.stderr)


def _pad(a: np.ndarray, n: int) -> np.ndarray:
    return a if len(a) == n else np.concatenate([a, np.repeat(a[-1:], n - len(a), axis=0)])


class _Interrupt:
    """SIGINT sets a flag; the sweep finishes the chunks in flight and stops cleanly."""

    def __init__(self):
        self.hit = False
        self._old = None

    def __enter__(self):
        def handler(signum, frame):
            if self.hit:  # a second Ctrl-C: stop now
                raise KeyboardInterrupt
            self.hit = True
            print("\ninterrupt: finishing the chunks in flight, then stopping (Ctrl-C again to abort)",
                  file=sys.stderr)

        try:
            self._old = signal.signal(signal.SIGINT, handler)
        except ValueError:  # not the main thread
            self._old = None
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


def run_sweep(spec: Spec, out_dir: Path | None = None, overwrite: bool = False, quiet: bool = False,
              process_id: int = 0, num_processes: int = 1, log=None, devices=None) -> dict:
    """Run (or resume) a sweep; returns a summary of this process's work.

    ``devices``: where the blocks run (default every local device). A row's values do not
    depend on it; a small sweep on one device saves compiling each block program again per
    device.

    Raises:
        store.DatasetMismatch: the directory holds a different dataset (and not ``overwrite``).
    """
    log = log or (lambda s: print(s, file=sys.stderr))
    out_dir = Path(out_dir) if out_dir else default_out_dir(spec)
    chunk_size = spec.chunk_size
    devices = jax.local_devices() if devices is None else list(devices)
    check_fit(spec, len(devices))
    ident = identity(spec, chunk_size)
    if not overwrite:  # a directory that cannot be resumed is refused before the accuracy check and any compile
        store.refuse_mismatch(out_dir, ident)
    # the chunks a resume would skip need no program (a stale dataset was refused just above)
    skip = set() if overwrite else store.finished_chunks(out_dir)
    ahead = [c for c in plan_chunks(spec, chunk_size) if c.index % num_processes == process_id and c.index not in skip]
    with _compiling_ahead(spec, ahead, devices):
        return _run_sweep(spec, out_dir, overwrite, quiet, process_id, num_processes, log, devices, ident)


def _run_sweep(spec, out_dir, overwrite, quiet, process_id, num_processes, log, devices, ident) -> dict:
    """:func:`run_sweep` after its set-up, while the next programs compile on a helper thread."""
    chunk_size = spec.chunk_size
    acc = None
    if spec.substeps == "auto":
        acc = _accuracy(spec, out_dir, ident, overwrite, devices, log if not quiet else None)
        spec = accuracy.resolved(spec, acc.get("substeps_by_controller") or acc["substeps"])
        ident["accuracy"] = acc
    store.prepare(out_dir, ident, overwrite, clear=process_id == 0)
    tag = f"p{process_id}."
    store.remove_stale_temporaries(out_dir, tag)

    chunks = plan_chunks(spec, chunk_size)
    mine = [c for c in chunks if c.index % num_processes == process_id]
    done = store.finished_chunks(out_dir)
    todo = [c for c in mine if c.index not in done]
    rows_mine = sum(c.stop - c.start for c in mine)
    rows_done = rows_mine - sum(c.stop - c.start for c in todo)

    samples = plant_samples(spec)
    shared = shared_columns(spec)
    meta_common = {
        "schema_version": SCHEMA_VERSION, "name": spec.name, "spec_hash": spec.hash, "spec": spec.text,
        "ehss_jax": __version__, "jax": jax.__version__, "precision": spec.precision, "seed": spec.seed,
        "device_count": len(devices), "platform": devices[0].platform, "process_count": num_processes,
        "chunk_size": chunk_size, "block": spec.block,
        **({"accuracy": {k: v for k, v in acc.items() if k != "probes"}} if acc else {}),
    }
    from tqdm import tqdm

    bar = tqdm(total=rows_mine, initial=rows_done, unit="var", disable=quiet or not sys.stderr.isatty(),
               dynamic_ncols=True, desc=spec.name, smoothing=0.1)
    t0 = time.perf_counter()
    compile_s, sim_rows, substeps_done, interrupted = {}, 0, 0, False
    with _Interrupt() as intr:
        # one chunk ahead: the next chunk's blocks are dispatched before this one's results are
        # gathered and written (start_chunk); an interrupt finishes and writes both
        nxt = start_chunk(spec, todo[0], samples, shared, devices) if todo else None
        for j, c in enumerate(todo):
            cur = nxt
            nxt = start_chunk(spec, todo[j + 1], samples, shared, devices) \
                if j + 1 < len(todo) and not intr.hit else None
            cols, used, metrics, traj = finish_chunk(spec, cur)
            n_real = c.stop - c.start
            if c.controller not in compile_s:
                compile_s[c.controller] = time.perf_counter() - cur.t_start  # first chunk: compile + run
            if traj is not None:  # before the part: a part present means its trajectories are too
                store.write_trajectories(out_dir, c.index, trajectory_table(cols, traj, spec), tag)
            table = _arrow_table(cols, used, metrics, n_real, meta_common, c, spec.substeps_for(c.controller))
            store.write_part(out_dir, c.index, table, tag)
            sim_rows += n_real
            substeps_done += n_real * spec.substeps_for(c.controller)
            bar.update(n_real)
            if intr.hit and nxt is None:
                interrupted = True
                break
    bar.close()
    wall = time.perf_counter() - t0
    import datetime

    manifest = store.write_manifest(out_dir, ident, {
        "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "wall_s": round(wall, 2), "rows_simulated": sim_rows, "process_id": process_id,
        "ehss_jax": __version__, "jax": jax.__version__, "devices": len(devices)})
    return {
        "out_dir": str(out_dir), "rows": spec.n_rows, "rows_simulated": sim_rows, "rows_skipped": rows_done,
        "chunks": len(chunks), "chunks_this_process": len(mine), "wall_s": wall,
        "variations_per_s": sim_rows / wall if wall > 0 and sim_rows else float("nan"),
        "substeps_per_s": spec.n_steps * substeps_done / wall if wall > 0 and sim_rows else float("nan"),
        "first_chunk_s": compile_s, "complete": manifest["complete"], "interrupted": interrupted,
        "devices": len(devices), "substeps": spec.run_substeps, "substeps_by_controller": spec.substeps_by_controller,
        "accuracy": acc,
    }


def _accuracy(spec: Spec, out_dir: Path, ident: dict, overwrite: bool, devices, log) -> dict:
    """The accuracy check's record for this run (see :mod:`.accuracy`).

    A resumed dataset keeps the count it was started with (its rows must not mix counts):
    the check then verifies that count on the probes plus the dataset's worst rows so far,
    and says so when it no longer meets the tolerance. A fresh run, or a rerun with
    ``overwrite``, chooses the count, with the old dataset's worst rows among the probes.
    """
    existing = store.read_identity(out_dir)
    resuming = not overwrite and existing is not None and store.mismatch(existing, ident) is None and \
        "accuracy" in existing
    worst = accuracy.worst_rows(out_dir, spec) if existing is not None and \
        existing.get("spec_hash") == ident["spec_hash"] else None
    if resuming:
        kept = existing["accuracy"]
        by = kept.get("substeps_by_controller") or {c: kept["substeps"] for c in spec.controllers}
        rec = accuracy.choose_substeps(spec, worst=worst, devices=devices, log=log,
                                       candidates={c: (by[c],) for c in spec.controllers})
        if not rec["certified"] and kept["certified"]:
            counts = substeps_text({"substeps": kept["substeps"], "substeps_by_controller": by})
            msg = (f"note: the dataset's substeps ({counts}) no longer meet {spec.tolerance_um:g} um on its worst "
                   f"rows (largest deviation {max(v or 0 for v in rec['max_dev_um'].values()):.3g} um); resuming "
                   "at that count anyway; rerun with --overwrite to choose again")
            print(msg, file=sys.stderr)
        return {**kept, "resume_check": {k: v for k, v in rec.items() if k != "probes"}}
    return accuracy.choose_substeps(spec, worst=worst, devices=devices, log=log)


def _arrow_table(cols, used, metrics, n_real, meta_common, chunk: Chunk, substeps: int) -> pa.Table:
    arrays = {
        "variation_id": pa.array(cols["variation_id"], pa.int64()),
        "sample_id": pa.array(cols["sample_id"], pa.int64()),
        "scenario_index": pa.array(cols["scenario_index"], pa.int32()),
        "controller": pa.array(cols["controller"].astype(str), pa.string()),
        "scenario": pa.array(cols["scenario"].astype(str), pa.string()),
    }
    if "map" in cols:
        arrays["map"] = pa.array(cols["map"].astype(str), pa.string())
    for k, v in used.items():
        arrays[k] = pa.array(v.astype(np.float64), pa.float64())
    for k in METRIC_COLUMNS + tuple(c for c in CONDITION_COLUMNS if c in metrics):
        v = metrics[k]
        arrays[k] = pa.array(v.astype(bool), pa.bool_()) if k in ("diverged", "theta_at_bound", "ill_conditioned") \
            else pa.array(v.astype(np.float64), pa.float64())
    table = pa.table(arrays)
    meta = {**meta_common, "chunk": chunk.index, "controller": chunk.controller, "rows": [chunk.start, chunk.stop],
            "substeps": substeps}
    return table.replace_schema_metadata({b"ehss": json.dumps(meta).encode()})


def trajectory_table(cols, traj: np.ndarray, spec: Spec) -> pa.Table:
    """Long-format trajectories of a chunk: one row per (variation, recorded sample)."""
    n, k, _ = traj.shape
    arrays = {
        "variation_id": pa.array(np.repeat(cols["variation_id"], k), pa.int64()),
        "controller": pa.array(np.repeat(cols["controller"].astype(str), k), pa.string()),
        "scenario": pa.array(np.repeat(cols["scenario"].astype(str), k), pa.string()),
    }
    for j, f in enumerate(TRAJ_FIELDS):
        arrays[f] = pa.array(traj[:, :, j].reshape(-1).astype(np.float64), pa.float64())
    meta = {"kind": "trajectories", "spec_hash": spec.hash, "record_every": spec.record_every}
    return pa.table(arrays).replace_schema_metadata({b"ehss": json.dumps(meta).encode()})


def summarize(out_dir: Path, rmse_spec_mm: float) -> list[dict]:
    """Per controller: runs, median and 95th percentile RMSE, share under the spec, diverged count,
    95th percentile of du_rms (valve chatter, which the RMSE hides), and the ill-conditioned count
    when the dataset has the conditioning columns."""
    import pandas as pd
    import pyarrow.dataset as pads

    names = set(pads.dataset(out_dir, format="parquet").schema.names)
    cond = "ill_conditioned" in names
    df = pd.read_parquet(out_dir, columns=["controller", "rmse_mm", "du_rms", "diverged"]
                         + (["ill_conditioned"] if cond else []))
    out = []
    for ctrl, g in df.groupby("controller", sort=False):
        live = g[~g["diverged"]]
        ok = live["rmse_mm"]
        out.append({
            "controller": ctrl, "runs": len(g),
            "median_rmse_mm": float(ok.median()) if len(ok) else math.nan,
            "p95_rmse_mm": float(ok.quantile(0.95)) if len(ok) else math.nan,
            "share_under_spec": float((ok < rmse_spec_mm).sum() / len(g)),
            "diverged": int(g["diverged"].sum()),
            "p95_du_rms": float(live["du_rms"].quantile(0.95)) if len(ok) else math.nan,
            **({"ill_conditioned": int(g["ill_conditioned"].sum())} if cond else {}),
        })
    return out
