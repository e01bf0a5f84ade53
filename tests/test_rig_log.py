"""The rig-log reader: round trips through Parquet and CSV, and one rejection per check."""

import hashlib
import json
import os

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from ehss_jax.experiments.rig_log import LogError, check_log, read_log, write_log
from ehss_jax.experiments.schema import SpecError

N, RATE = 2000, 1000.0


def good(n=N, t0=5.0):
    """A valid log as columns: 2 V sine command, mm-scale position in m, pressures around 3.5 MPa."""
    t = t0 + np.arange(n) / RATE
    w = 2 * np.pi * 3.0 * t
    return {"t": t, "u": 2.0 * np.sin(w), "y": 0.01 * np.sin(w - 0.3),
            "P1": 3.5e6 + 2e5 * np.sin(w), "P2": 3.5e6 - 2e5 * np.sin(w)}


def frame(**changes):
    """The good log as a frame with columns replaced (None drops one)."""
    cols = good()
    for k, v in changes.items():
        if v is None:
            cols.pop(k)
        else:
            cols[k] = v
    return pd.DataFrame(cols)


def with_value(col, i, v):
    x = good()[col].copy()
    x[i] = v
    return x


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_round_trip(tmp_path, suffix):
    cols = good()
    path = tmp_path / f"log{suffix}"
    meta = {"rig": "bench-2", "umax": 10.0}
    write_log(path, **cols, meta=meta)
    log = read_log(path)
    for k, v in cols.items():
        got = getattr(log, k)
        assert got.dtype == np.float64
        np.testing.assert_array_equal(got, v)
    assert log.rate == pytest.approx(RATE, rel=1e-9)
    assert log.source == str(path)
    assert log.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    if suffix == ".parquet":
        assert json.loads(pq.read_schema(path).metadata[b"ehss_log"]) == meta
    assert os.listdir(tmp_path) == [path.name]  # no temporary file left behind


def test_without_pressures_and_extra_columns(tmp_path):
    cols = good()
    path = tmp_path / "log.csv"
    write_log(path, cols["t"], cols["u"], cols["y"])
    log = read_log(path)
    assert log.P1 is None and log.P2 is None
    df = frame()
    df["temperature"] = "warm"  # not a number, but not a column the log uses
    assert check_log(df).sha256 == ""


def test_overwrite_is_atomic_and_clean(tmp_path):
    path = tmp_path / "log.parquet"
    write_log(path, **good())
    c = good(t0=0.0)
    write_log(path, **c)
    assert os.listdir(tmp_path) == [path.name]
    np.testing.assert_array_equal(read_log(path).t, c["t"])


def test_arrays_are_own_writable_copies():
    df = frame()
    log = check_log(df)
    for k in ("t", "u", "y", "P1", "P2"):
        x = getattr(log, k)
        assert x.flags.writeable and not np.shares_memory(x, df[k].to_numpy()), k
    df.loc[0, "t"] = -1.0
    assert log.t[0] == 5.0


def test_limits_are_inclusive_and_follow_the_arguments():
    u = good()["u"].copy()
    u[10] = 10.5  # at the 5 % margin
    p = good()["P1"].copy()
    p[20] = -0.05 * 7e6  # sensor noise below zero
    t = good()["t"].copy()
    t[300:] += 0.005 / RATE  # one spacing 0.5 % long
    check_log(frame(u=u, P1=p, t=t))
    check_log(frame(u=good()["u"] * 10), umax=20.0)
    check_log(frame(y=good()["y"] * 20), stroke=0.3)
    check_log(frame(P1=good()["P1"] / 10, P2=good()["P2"] / 10), Ps=7e5)


def test_log_error_is_a_spec_error():
    # the CLI maps SpecError to exit status 2
    assert issubclass(LogError, SpecError)


def t_ms():
    return np.arange(N, dtype=float)  # the 1 kHz log with t in ms


def jitter():
    t = good()["t"].copy()
    t[5::10] += 0.015 / RATE  # every tenth sample 1.5 % late
    return t


def t_back():
    t = good()["t"].copy()
    t[100] = t[98]
    return t


CASES = {
    "y missing": (dict(y=None), ["column 'y' is missing", "'t'"]),
    "case": (dict(y=None, Y=good()["y"]), ["column 'y' is missing", "found 'Y'", "case-sensitive"]),
    "P2 missing": (dict(P2=None), ["'P2' is missing", "P1 and P2"]),
    "P1 missing": (dict(P1=None), ["'P1' is missing", "P2 and P1"]),
    "u nan": (dict(u=with_value("u", 37, np.nan)), ["u is nan", "row 37 (t = 5.037 s)", "finite"]),
    "y inf": (dict(y=with_value("y", 5, np.inf)), ["y is inf", "row 5 (t = 5.005 s)"]),
    "t nan": (dict(t=with_value("t", 9, np.nan)), ["t is nan", "row 9"]),
    "P2 -inf": (dict(P2=with_value("P2", 1999, -np.inf)), ["P2 is -inf", "row 1999"]),
    "u bool": (dict(u=np.arange(N) % 2 == 0), ["u holds bool", "numbers"]),
    "short": (dict(), ["t has 499 samples", "at least 500"]),
    "t repeat": (dict(t=with_value("t", 100, 5.099)), ["t is not increasing at row 100 (t = 5.099 s)"]),
    "t back": (dict(t=t_back()), ["t is not increasing at row 100 (t = 5.098 s)"]),
    "gap": (dict(t=np.where(np.arange(N) >= 700, good()["t"] + 1 / RATE, good()["t"])),
            ["t has a gap at row 700 (t = 5.701 s)", "spacing 0.002 s against the median 0.001 s",
             "within 1 %"]),
    "jitter": (dict(t=jitter()), ["t has a gap at row 5 (t = 5.005015 s)", "spacing 0.001015 s", "within 1 %"]),
    "t in ms": (dict(t=t_ms()), ["rate of 1 Hz", "t must be in seconds", "t is in ms"]),
    "t in us": (dict(t=t_ms() * 1e3), ["t is in µs", "t must be in seconds"]),
    "rate too high": (dict(t=np.arange(N) * 1e-6), ["1e+06 Hz", "100 kHz", "t must be in seconds"]),
    "u in mV": (dict(u=with_value("u", 40, 250.0)), ["u reaches 250 V", "±10 V", "|u| <= 10.5 V",
                                                      "row 40 (t = 5.04 s)", "applied command in V"]),
    "u negative": (dict(u=with_value("u", 41, -11.0)), ["u reaches -11 V", "row 41"]),
    "u constant": (dict(u=np.full(N, 1.5)), ["u is constant", "excites nothing"]),
    "y in mm": (dict(y=good()["y"] * 1e3), ["y reaches", "|y| <= 0.15 m", "y must be in m"]),
    "P1 in bar": (dict(P1=good()["P1"] / 1e5), ["P1 peaks at", "P1 must be in Pa (bar or MPa?)"]),
    "P2 in MPa": (dict(P2=good()["P2"] / 1e6), ["P2 peaks at", "bar or MPa"]),
    "P2 high": (dict(P2=with_value("P2", 60, 8e6)), ["P2 is 8e+06 Pa at row 60", "7.7e+06", "Ps"]),
    "P1 low": (dict(P1=with_value("P1", 61, -4e5)), ["P1 is -400000 Pa at row 61", "-350000"]),
}
_text = good()["u"].astype(object)
_text[3] = "1,5"  # a decimal comma
CASES["u text"] = (dict(u=_text), ["u is not numeric at row 3 (t = 5.003 s)", "'1,5'"])


@pytest.mark.parametrize("case", list(CASES))
def test_rejected(case):
    changes, phrases = CASES[case]
    df = frame(**changes)
    if case == "short":
        df = df.iloc[:499]
    with pytest.raises(LogError) as e:
        check_log(df, source="bench.csv")
    msg = str(e.value)
    assert msg.startswith("bench.csv: ")
    for phrase in phrases:
        assert phrase in msg, msg


def test_duplicate_column():
    df = pd.concat([frame(), frame()[["u"]]], axis=1)
    with pytest.raises(LogError, match="column 'u' appears 2 times"):
        check_log(df)


def test_csv_in_mm_fails_naming_the_path(tmp_path):
    cols = good()
    path = tmp_path / "rig.csv"
    write_log(path, cols["t"], cols["u"], cols["y"] * 1e3)
    with pytest.raises(LogError, match=r"rig\.csv: y reaches .* y must be in m"):
        read_log(path)


def test_csv_text_in_a_column(tmp_path):
    path = tmp_path / "rig.csv"
    cols = good()
    lines = ["t,u,y"] + [f"{a},{b},{c}" for a, b, c in zip(cols["t"], cols["u"], cols["y"])]
    lines[1 + 12] = f"{cols['t'][12]},n/a?,0.0"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(LogError, match=r"u is not numeric at row 12 \(t = 5\.012 s\): 'n/a\?'"):
        read_log(path)


@pytest.mark.parametrize("name, content, phrase", [
    ("log.txt", b"t,u,y\n", "must be a .parquet or .csv"),
    ("log", b"t,u,y\n", "without suffix"),
    ("absent.parquet", None, "no such log file"),
    ("broken.parquet", b"PAR1 this is not parquet", "cannot read the log as parquet"),
    ("empty.csv", b"", "cannot read the log as csv"),
    ("folder.csv", "dir", "cannot read the log"),
])
def test_unreadable(tmp_path, name, content, phrase):
    path = tmp_path / name
    if content == "dir":
        path.mkdir()
    elif content is not None:
        path.write_bytes(content)
    with pytest.raises(LogError) as e:
        read_log(path)
    assert str(path) in str(e.value) and phrase in str(e.value)


def test_write_log_rejects_bad_arguments(tmp_path):
    c = good()
    with pytest.raises(ValueError, match="P1 and P2 together"):
        write_log(tmp_path / "a.parquet", c["t"], c["u"], c["y"], P1=c["P1"])
    with pytest.raises(ValueError, match="differ in length"):
        write_log(tmp_path / "a.csv", c["t"], c["u"][:-1], c["y"])
    with pytest.raises(LogError, match="must be a .parquet or .csv"):
        write_log(tmp_path / "a.xlsx", c["t"], c["u"], c["y"])
    assert os.listdir(tmp_path) == []
