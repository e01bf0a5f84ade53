"""A measured rig log for identification: read it, validate it, write one.

A log is a table of samples at a fixed rate, one row per sample, with the columns

    t   time [s], strictly increasing and uniformly spaced (any start)
    u   valve command [V]; u[k] is the command applied over [t_k, t_k+1) (zero-order hold)
    y   measured piston position [m], sampled at t_k (|y| <= the half stroke)
    P1  chamber pressures [Pa], optional, but both or neither
    P2

in a Parquet (``.parquet``) or CSV (``.csv``) file. Names are case-sensitive; other
columns are ignored. :func:`check_log` validates a frame and raises :class:`LogError`
(a :class:`~ehss_jax.experiments.schema.SpecError`, so the CLI exits with status 2) whose
message names the column, what is wrong and what is allowed; for a row problem it gives
the first offending row as a 0-based position among the data rows (the CSV header is not
a row) with its t. Most checks are there to catch a log in the wrong units (t in ms,
y in mm, P in bar), which would otherwise identify a nonsensical plant without complaint.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from .schema import SpecError
from .store import atomic_write_bytes

MIN_SAMPLES = 500
RATE_RANGE = (100.0, 100e3)  # Hz
SPACING_TOL = 0.01  # relative to the median spacing
U_MARGIN = 1.05  # |u| <= 1.05 umax: a command slightly past the valve's rating is still a command in V
P_RANGE = (-0.05, 1.1)  # times Ps: sensor noise dips below 0, pressure peaks overshoot Ps
P_UNIT_FLOOR = 1e3  # Pa: a working hydraulic chamber never peaks this low, so such a log is in bar or MPa
META_KEY = b"ehss_log"
# pandas 2's default float parser may be off by an ulp; pandas 3 parses exactly by default and
# deprecates the switch. Exact parsing keeps a CSV log's values (and identification) bit-for-bit.
_CSV_EXACT = {"float_precision": "round_trip"} if int(pd.__version__.split(".")[0]) < 3 else {}


class LogError(SpecError):
    """A rig log is unreadable or invalid; the message names the column and what is allowed."""


class RigLog(NamedTuple):
    """A validated log; arrays are float64 copies of shape (n,)."""

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    P1: np.ndarray | None
    P2: np.ndarray | None
    rate: float  # 1 / median spacing of t [Hz]
    source: str  # the path as given ("log" or the caller's label for a frame)
    sha256: str  # of the file's bytes; "" for a frame


def _at(t: np.ndarray | None, i: int) -> str:
    return f"row {i}" if t is None else f"row {i} (t = {t[i]:.9g} s)"


def _column(df: pd.DataFrame, name: str, t: np.ndarray | None, where: str) -> np.ndarray:
    """Column ``name`` as a finite float64 copy; ``t`` (already checked) locates bad rows."""
    s = df[name]
    if isinstance(s, pd.DataFrame):
        raise LogError(f"{where}column '{name}' appears {s.shape[1]} times: it must appear once")
    # to_numeric would turn booleans and timestamps into numbers that mean nothing here
    if s.dtype.kind in "bmM":
        raise LogError(f"{where}{name} holds {s.dtype} values: it must hold numbers")
    num = pd.to_numeric(s, errors="coerce")
    bad = (num.isna() & s.notna()).to_numpy()
    if bad.any():
        i = int(np.argmax(bad))
        raise LogError(f"{where}{name} is not numeric at {_at(t, i)}: {s.iloc[i]!r}")
    if num.dtype.kind not in "iuf":
        raise LogError(f"{where}{name} holds {num.dtype} values: it must hold real numbers")
    x = np.array(num.to_numpy(dtype=np.float64, na_value=np.nan), dtype=np.float64, copy=True)
    bad = ~np.isfinite(x)
    if bad.any():
        i = int(np.argmax(bad))
        raise LogError(f"{where}{name} is {x[i]} at {_at(t, i)}: every value must be finite")
    return x


def _missing(name: str, names: list[str], where: str) -> LogError:
    near = [c for c in names if c.lower() == name.lower()]
    if near:
        hint = f"found {near[0]!r}: names are case-sensitive"
    else:
        shown = ", ".join(map(repr, names[:8])) + (", ..." if len(names) > 8 else "")
        hint = f"the log has {shown or 'no columns'}"
    return LogError(f"{where}column {name!r} is missing ({hint})")


def _peak(x: np.ndarray) -> float:
    """The value of largest magnitude, sign kept (the message shows which way it went)."""
    return float(x[np.argmax(np.abs(x))])


def check_log(df: pd.DataFrame, *, source: str = "log", umax: float = 10.0, stroke: float = 0.15,
              Ps: float = 7e6) -> RigLog:
    """Validate a log frame (see the module docstring) and return it as a :class:`RigLog`.

    ``umax`` [V], ``stroke`` (half stroke) [m] and ``Ps`` (supply pressure) [Pa] set the
    allowed ranges. Raises :class:`LogError`, its message prefixed by ``source``.
    """
    where = f"{source}: "
    names = [str(c) for c in df.columns]
    for name in ("t", "u", "y"):
        if name not in names:
            raise _missing(name, names, where)
    has_p = [p in names for p in ("P1", "P2")]
    if has_p[0] != has_p[1]:
        there, absent = ("P1", "P2") if has_p[0] else ("P2", "P1")
        err = _missing(absent, names, where)
        raise LogError(f"{err}: {there} and {absent} come together (both or neither)")

    t = _column(df, "t", None, where)
    u = _column(df, "u", t, where)
    y = _column(df, "y", t, where)
    P = [_column(df, p, t, where) for p in ("P1", "P2")] if has_p[0] else [None, None]

    n = t.size
    if n < MIN_SAMPLES:
        raise LogError(f"{where}t has {n} samples: identification needs at least {MIN_SAMPLES}")

    dt = np.diff(t)
    back = dt <= 0
    if back.any():
        i = int(np.argmax(back)) + 1
        raise LogError(f"{where}t is not increasing at {_at(t, i)}: it must be strictly increasing")

    # the rate before the gaps: a log in ms has uniform spacing, and "t must be in seconds" is the
    # message that helps there
    med = float(np.median(dt))
    rate = 1.0 / med
    lo, hi = RATE_RANGE
    if not lo <= rate <= hi:
        unit = next((name for f, name in ((1e3, "ms"), (1e6, "µs"), (1e9, "ns")) if lo <= rate * f <= hi), None)
        hint = f" (a rate of {rate:.6g} Hz suggests t is in {unit})" if unit and rate < lo else ""
        raise LogError(f"{where}t gives a sample rate of {rate:.6g} Hz (median spacing {med:.6g} s), allowed "
                       f"{lo:g} Hz to {hi / 1e3:g} kHz: t must be in seconds{hint}")
    off = np.abs(dt - med) > SPACING_TOL * med
    if off.any():
        k = int(np.argmax(off))
        raise LogError(f"{where}t has a gap at {_at(t, k + 1)}: spacing {dt[k]:.6g} s against the median "
                       f"{med:.6g} s (allowed within {SPACING_TOL * 100:g} %); ehss needs a fixed sample rate")

    ulim = U_MARGIN * umax
    v = _peak(u)
    if abs(v) > ulim:
        first = int(np.argmax(np.abs(u) > ulim))
        raise LogError(f"{where}u reaches {v:.6g} V, beyond the valve's ±{umax:g} V (allowed |u| <= {ulim:g} V), "
                       f"first at {_at(t, first)}: u must be the applied command in V")
    if np.ptp(u) == 0:
        raise LogError(f"{where}u is constant (u = {u[0]:g} V throughout): the log excites nothing")

    v = _peak(y)
    if abs(v) > stroke:
        first = int(np.argmax(np.abs(y) > stroke))
        raise LogError(f"{where}y reaches {v:.6g} m, beyond the stroke ±{stroke:g} m (allowed |y| <= {stroke:g} m), "
                       f"first at {_at(t, first)}: y must be in m (a log in mm?)")

    plo, phi = P_RANGE[0] * Ps, P_RANGE[1] * Ps
    for name, p in zip(("P1", "P2"), P):
        if p is None:
            continue
        v = _peak(p)
        if abs(v) < P_UNIT_FLOOR:
            raise LogError(f"{where}{name} peaks at {v:.6g} Pa (allowed [{plo:.6g}, {phi:.6g}] Pa with Ps = "
                           f"{Ps:g} Pa): {name} must be in Pa (bar or MPa?)")
        out = (p < plo) | (p > phi)
        if out.any():
            first = int(np.argmax(out))
            raise LogError(f"{where}{name} is {p[first]:.6g} Pa at {_at(t, first)}, allowed [{plo:.6g}, {phi:.6g}] Pa "
                           f"(-5 % to 110 % of Ps = {Ps:g} Pa): {name} must be in Pa")

    return RigLog(t, u, y, P[0], P[1], rate, str(source), "")


def read_log(path, *, umax: float = 10.0, stroke: float = 0.15, Ps: float = 7e6) -> RigLog:
    """Load a ``.parquet`` or ``.csv`` log and validate it with :func:`check_log`."""
    p = Path(path)
    kind = p.suffix.lower()
    if kind not in (".parquet", ".csv"):
        raise LogError(f"{path}: a log must be a .parquet or .csv file, not {p.suffix or 'a file without suffix'!r}")
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise LogError(f"{path}: no such log file") from None
    except OSError as e:
        raise LogError(f"{path}: cannot read the log: {e}") from None
    # parse the bytes that were hashed, so sha256 identifies exactly the data identified from
    try:
        if kind == ".parquet":
            df = pq.read_table(pa.BufferReader(data)).to_pandas()
        else:
            df = pd.read_csv(io.BytesIO(data), **_CSV_EXACT)
    except (OSError, ValueError, pa.ArrowException) as e:
        raise LogError(f"{path}: cannot read the log as {kind[1:]}: {e}") from None
    log = check_log(df, source=str(path), umax=umax, stroke=stroke, Ps=Ps)
    return log._replace(sha256=hashlib.sha256(data).hexdigest())


def write_log(path, t, u, y, P1=None, P2=None, meta: dict | None = None) -> None:
    """Write a log as Parquet or CSV (by suffix), atomically: a reader sees the old file or the whole new one.

    Parquet stores ``meta`` as JSON under the schema metadata key ``b"ehss_log"``; CSV has no
    place for it, so there it is not written. The log is not validated (tests write bad ones).
    """
    p = Path(path)
    kind = p.suffix.lower()
    if kind not in (".parquet", ".csv"):
        raise LogError(f"{path}: a log must be a .parquet or .csv file, not {p.suffix or 'a file without suffix'!r}")
    if (P1 is None) != (P2 is None):
        raise ValueError("write_log: give P1 and P2 together (both or neither)")
    cols = {"t": t, "u": u, "y": y} | ({} if P1 is None else {"P1": P1, "P2": P2})
    cols = {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in cols.items()}
    if len({v.size for v in cols.values()}) != 1:
        raise ValueError(f"write_log: columns differ in length: { {k: v.size for k, v in cols.items()} }")
    if kind == ".parquet":
        table = pa.table(cols)
        if meta is not None:
            table = table.replace_schema_metadata({META_KEY: json.dumps(meta).encode()})
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        data = sink.getvalue().to_pybytes()
    else:
        # pandas writes floats by repr, which read_log's round_trip parser reads back exactly
        data = pd.DataFrame(cols).to_csv(index=False).encode()
    atomic_write_bytes(p, data)
