"""Parquet dataset directories: atomic part files, identity file, derived manifest, resume.

Layout of a dataset directory::

    _dataset.json          identity: spec text and hash, chunk size, row and chunk counts
    part-000000.parquet    one file per chunk, written to a hidden temporary name,
    part-000001.parquet    fsynced, then renamed: a part either exists whole or not at all
    _manifest.json         derived from the parts present (rewritten after every run)
    _trajectories/         when the spec records them: part-NNNNNN.parquet per chunk, long
                           format (variation_id, controller, scenario, t, x1d, y, e, u, ...),
                           written before the chunk's part, so a part implies its trajectories

Files starting with ``_`` or ``.`` are ignored by pyarrow/pandas dataset discovery, so
``pandas.read_parquet(DIR)``, ``pyarrow.dataset.dataset(DIR)`` and DuckDB's
``read_parquet('DIR/*.parquet')`` see exactly the finished parts. Because the manifest
is derived and parts are atomic, a process killed at any instant leaves a directory that
a rerun resumes from.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

DATASET_FILE = "_dataset.json"
TRAJ_DIR = "_trajectories"
MANIFEST_FILE = "_manifest.json"
PART_RE = re.compile(r"^part-(\d{6,})\.parquet$")


class DatasetMismatch(ValueError):
    """The output directory holds a different dataset (exit 2 unless --overwrite)."""


def part_name(chunk: int) -> str:
    return f"part-{chunk:06d}.parquet"


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; the result is an ordinary file
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_table_atomic(path: Path, table: pa.Table, tag: str = "") -> Path:
    """Write a Parquet file under a hidden temporary name, fsync, rename: it exists whole or not at all."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.{tag}{os.getpid()}.tmp"
    try:
        pq.write_table(table, tmp, compression="zstd")
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_part(out_dir: Path, chunk: int, table: pa.Table, tag: str = "") -> Path:
    """Write one chunk's table atomically; returns the final path."""
    return write_table_atomic(out_dir / part_name(chunk), table, tag)


def write_trajectories(out_dir: Path, chunk: int, table: pa.Table, tag: str = "") -> Path:
    """Write one chunk's recorded trajectories atomically under ``_trajectories/``."""
    d = out_dir / TRAJ_DIR
    d.mkdir(exist_ok=True)
    return write_table_atomic(d / part_name(chunk), table, tag)


def read_trajectories(out_dir: Path, variation_ids=None):
    """The recorded trajectories of a dataset as a pandas DataFrame (None when none were recorded)."""
    import pandas as pd
    import pyarrow.dataset as ds

    d = Path(out_dir) / TRAJ_DIR
    if not d.is_dir() or not any(PART_RE.match(p.name) for p in d.iterdir()):
        return None
    dset = ds.dataset(d, format="parquet")
    filt = None if variation_ids is None else ds.field("variation_id").isin(list(map(int, variation_ids)))
    return dset.to_table(filter=filt).to_pandas() if filt is not None else pd.read_parquet(d)


def finished_chunks(out_dir: Path) -> set[int]:
    if not out_dir.is_dir():
        return set()
    return {int(m.group(1)) for p in out_dir.iterdir() if (m := PART_RE.match(p.name))}


def read_identity(out_dir: Path) -> dict | None:
    try:
        return json.loads((out_dir / DATASET_FILE).read_text())
    except FileNotFoundError:
        return None


def prepare(out_dir: Path, identity: dict, overwrite: bool, clear: bool = True) -> None:
    """Make ``out_dir`` ready for a run of the dataset described by ``identity``.

    A directory holding the same dataset (same spec hash, chunk size and engine revision) is
    resumed, unless ``overwrite``. A different one is refused unless ``overwrite``
    (:func:`mismatch` says why). ``overwrite`` removes the parts first, whichever dataset they
    belong to (only where ``clear``: in a multi-process run only process 0 clears).

    Raises:
        DatasetMismatch: with a message saying what differs.
    """
    if not overwrite:
        refuse_mismatch(out_dir, identity)
    elif clear and out_dir.is_dir():
        clear_dataset(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if read_identity(out_dir) != identity:
        atomic_write_bytes(out_dir / DATASET_FILE, (json.dumps(identity, indent=2) + "\n").encode())


def mismatch(existing: dict | None, identity: dict) -> str | None:
    """Why a directory whose identity is ``existing`` cannot be resumed as ``identity`` (None: it can)."""
    if existing is None:
        return "it holds part files but no _dataset.json"
    if existing.get("spec_hash") != identity["spec_hash"]:
        return (f"it holds dataset '{existing.get('name')}' of spec hash {existing.get('spec_hash')}, "
                f"this spec's hash is {identity['spec_hash']}")
    if existing.get("chunk_size") != identity["chunk_size"]:
        return (f"it was written with chunk_size {existing.get('chunk_size')}, this run uses "
                f"{identity['chunk_size']} (pass --chunk-size {existing.get('chunk_size')} to resume)")
    # identities written before the field existed are revision 1
    old, new = existing.get("engine_revision", 1), identity.get("engine_revision", 1)
    if old != new:
        return (f"its rows were simulated by engine revision {old}, this ehss_jax is revision {new}, and a "
                "resume would mix rows of two integrators")
    return None


def refuse_mismatch(out_dir: Path, identity: dict) -> None:
    """Raise :class:`DatasetMismatch` where ``out_dir`` holds a dataset other than ``identity``'s
    (or parts without an identity); nothing where it is empty, absent or the same dataset."""
    existing = read_identity(out_dir)
    leftovers = out_dir.is_dir() and any(PART_RE.match(p.name) for p in out_dir.iterdir())
    if existing is None and not leftovers:
        return
    why = mismatch(existing, identity)
    if why is not None:
        raise DatasetMismatch(f"output directory '{out_dir}' holds a different dataset: {why}; "
                              "use --overwrite to replace it or --out to write elsewhere")


def clear_dataset(out_dir: Path) -> None:
    """Remove the files a dataset consists of (parts, temporaries, identity, manifest) and nothing else."""
    traj = out_dir / TRAJ_DIR
    for d in (out_dir, traj) if traj.is_dir() else (out_dir,):
        for p in d.iterdir():
            if PART_RE.match(p.name) or p.name in (DATASET_FILE, MANIFEST_FILE) or \
                    (p.name.startswith(".part-") and p.name.endswith(".tmp")):
                p.unlink()


def remove_stale_temporaries(out_dir: Path, tag: str) -> None:
    """Temporaries this process tag left when killed (other processes' ones are theirs)."""
    for p in [*out_dir.glob(f".part-*.{tag}*.tmp"), *out_dir.glob(f"{TRAJ_DIR}/.part-*.{tag}*.tmp")]:
        p.unlink(missing_ok=True)


def write_manifest(out_dir: Path, identity: dict, last_run: dict | None = None) -> dict:
    """Rewrite the manifest from the parts present (plus what the last run reports); returns it."""
    parts = sorted(finished_chunks(out_dir))
    rows = 0
    entries = []
    for c in parts:
        meta = pq.read_metadata(out_dir / part_name(c))
        rows += meta.num_rows
        entries.append({"file": part_name(c), "chunk": c, "rows": meta.num_rows})
    manifest = {
        "schema_version": identity["schema_version"], "name": identity["name"], "spec_hash": identity["spec_hash"],
        "n_rows": identity["n_rows"], "n_chunks": identity["n_chunks"], "rows_present": rows,
        "complete": len(parts) == identity["n_chunks"], "parts": entries,
    }
    if last_run:
        manifest["last_run"] = last_run
    atomic_write_bytes(out_dir / MANIFEST_FILE, (json.dumps(manifest, indent=2) + "\n").encode())
    return manifest
