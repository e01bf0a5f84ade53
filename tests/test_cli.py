"""The ``ehss`` command: outputs, overrides, and bad input (exit 2, field named, nothing written)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from ehss_jax import cli
from ehss_jax.experiments.gains import read_gains_file, write_gains_file
from ehss_jax.experiments.gains import paper


def run(capsys, *argv):
    try:
        rc = cli.main(list(argv))
    except SystemExit as exc:  # argparse's own usage errors
        rc = exc.code
    out = capsys.readouterr()
    return rc, out.out, out.err


BAD = [
    (("simulate", "--controller", "lqr"), "--controller"),
    (("simulate", "--controller", "pid", "--scenario", "s99"), "--scenario"),
    (("simulate", "--controller", "pid", "--sensors", "perfect"), "--sensors"),
    (("simulate", "--controller", "pid", "--set", "plant.mm=3"), "plant.mm"),
    (("simulate", "--controller", "pid", "--set", "valve.kq=3"), "valve.kq"),
    (("simulate", "--controller", "pid", "--set", "pid.kp=fast"), "pid.kp"),
    (("simulate", "--controller", "pid", "--set", "plant.m=0"), "plant.m"),
    (("simulate", "--controller", "pid", "--set", "plant.m=-40"), "plant.m"),
    (("simulate", "--controller", "pid", "--set", "friction.Fs=20"), "friction.Fs"),
    (("simulate", "--controller", "pid", "--set", "friction.sigma0=nan"), "friction.sigma0"),
    (("simulate", "--controller", "pid", "--set", "plant.beta=inf"), "plant.beta"),
    (("simulate", "--controller", "pid", "--set", "sensors.delay=2"), "sensors.delay"),
    (("simulate", "--controller", "pid", "--set", "plant"), "plant"),
    (("simulate", "--controller", "pid", "--duration", "-1"), "--duration"),
    (("simulate", "--controller", "pid", "--substeps", "0"), "--substeps"),
    # every metric ignores the samples before the settle time (1 s): a run that ends there has none
    (("simulate", "--controller", "pid", "--duration", "1"), "--duration"),
    (("simulate", "--controller", "pid", "--duration", "1.5", "--set", "scenario.settle=2"), "--duration"),
    (("table", "--duration", "0.5"), "--duration"),
    (("simulate", "--controller", "pid", "--record-every", "0"), "--record-every"),
    (("simulate", "--controller", "pid", "--record-every", "-3"), "--record-every"),
    (("simulate", "--controller", "pid", "--record-every", "3"), "must divide the run's 8000 samples"),
    (("table", "--set", "scenario.amp=0.01"), "scenario.amp"),
    (("table", "--set", "wfc.k1=-5"), "wfc.k1"),
]


@pytest.mark.parametrize("argv,field", BAD, ids=[" ".join(a[1:]) for a, _ in BAD])
def test_bad_input_exits_2_naming_the_field(capsys, tmp_path, argv, field):
    traj = tmp_path / "t.parquet"
    extra = ("--trajectory", str(traj)) if argv[0] == "simulate" else ("--out", str(tmp_path / "x.parquet"))
    rc, out, err = run(capsys, *argv, *extra)
    assert rc == 2
    assert field in err
    assert out == ""
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_did_you_mean_and_allowed_range(capsys):
    rc, _, err = run(capsys, "simulate", "--controller", "pid", "--set", "friction.sigam0=1e5")
    assert rc == 2 and "did you mean 'friction.sigma0'" in err
    rc, _, err = run(capsys, "simulate", "--controller", "pid", "--set", "plant.m=0")
    assert rc == 2 and "(0, inf) kg" in err


def test_bad_gains_file_exits_2(capsys, tmp_path):
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"pid": {"kpp": 3.0}}))
    rc, _, err = run(capsys, "simulate", "--controller", "pid", "--gains", str(g))
    assert rc == 2 and "pid.kpp" in err and "did you mean 'kp'" in err
    g.write_text(json.dumps({"pdi": {"kp": 3.0}}))
    rc, _, err = run(capsys, "simulate", "--controller", "pid", "--gains", str(g))
    assert rc == 2 and "'pdi'" in err
    rc, _, err = run(capsys, "simulate", "--controller", "pid", "--gains", str(tmp_path / "missing.json"))
    assert rc == 2 and "does not exist" in err


def test_console_script_exit_status():
    """The installed entry point, not only main(): exit status 2 and the field on stderr."""
    script = Path(sys.executable).with_name("ehss")
    exe = [str(script)] if script.exists() else [sys.executable, "-m", "ehss_jax.cli"]
    p = subprocess.run(exe + ["simulate", "--controller", "pid", "--set", "friction.Fs=1"], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2 and "friction.Fs" in p.stderr


def test_simulate_prints_one_json_line_and_writes_trajectory(capsys, tmp_path):
    traj = tmp_path / "traj.parquet"
    rc, out, _ = run(capsys, "simulate", "--controller", "wfc", "--scenario", "s30_050", "--duration", "1.2",
                     "--trajectory", str(traj), "--record-every", "4")
    assert rc == 0
    lines = out.strip().splitlines()
    assert len(lines) == 1
    rec = json.loads(lines[0])
    assert rec["controller"] == "wfc" and rec["diverged"] is False and rec["rmse_mm"] > 0
    df = pd.read_parquet(traj)
    assert len(df) == 1200 // 4
    assert {"t", "x1d", "y", "e", "u", "P1", "P2", "z", "xv"} <= set(df.columns)
    e = (df["x1d"] - df["y"]).to_numpy()
    np.testing.assert_allclose(df["e"], e)
    # the trajectory is the one the metrics came from: decimated RMSE after the settle window is close
    sel = df["t"] >= 1.0
    assert abs(np.sqrt(np.mean((1e3 * e[sel]) ** 2)) - rec["rmse_mm"]) < 0.5 * rec["rmse_mm"]


def test_set_overrides_reach_the_simulation(capsys):
    args = ("simulate", "--controller", "pid", "--scenario", "s30_050", "--duration", "1.2", "--sensors", "clean")
    _, base, _ = run(capsys, *args)
    _, heavy, _ = run(capsys, *args, "--set", "plant.m=200")
    _, slow, _ = run(capsys, *args, "--set", "pid.kp=50", "--set", "pid.ki=0", "--set", "pid.kd=0")
    b, h, s = (json.loads(x)["rmse_mm"] for x in (base, heavy, slow))
    assert h != b and s > 5 * b  # a weak P controller lags far behind the tuned PID


def test_table_prints_and_writes_parquet(capsys, tmp_path):
    out_file = tmp_path / "t2.parquet"
    # 2 s as elsewhere (one compile); an explicit count: the auto check on these rows is test_evaluator's
    rc, out, _ = run(capsys, "table", "--duration", "2", "--substeps", "3", "--out", str(out_file))
    assert rc == 0
    assert "ordering held in" in out and "w/FC" in out and "ours / paper" in out
    df = pd.read_parquet(out_file)
    assert len(df) == 15
    assert set(df["controller"]) == {"pid", "bsc", "wfc"}
    assert df.loc[(df.scenario == "s30_025") & (df.controller == "pid"), "paper_rmse_mm"].item() == 0.2583
    assert np.isnan(df.loc[(df.scenario == "s30_050_load") & (df.controller == "wfc"), "paper_rmse_mm"].item())
    meta = json.loads(pq.read_schema(out_file).metadata[b"ehss"])
    assert meta["sensors"] == "bench" and set(meta["ordering"]) == set(df["scenario"])
    for sid, held in meta["ordering"].items():
        r = df[df.scenario == sid].set_index("controller")["rmse_mm"]
        assert held == bool(r["pid"] > r["bsc"] > r["wfc"])


def test_gains_file_round_trip(capsys, tmp_path):
    setup = paper()._replace(pid=paper().pid._replace(kp=777.0))
    path = tmp_path / "g.json"
    write_gains_file(path, setup, ["pid", "wfc"], {"note": "test"})
    g = read_gains_file(path)
    assert g["pid"]["kp"] == 777.0 and set(g) == {"pid", "wfc"}
    rc, out, _ = run(capsys, "simulate", "--controller", "pid", "--duration", "1.2", "--gains", str(path),
                     "--sensors", "clean")
    rc2, out2, _ = run(capsys, "simulate", "--controller", "pid", "--duration", "1.2", "--set", "pid.kp=777",
                       "--sensors", "clean")
    assert rc == rc2 == 0
    assert json.loads(out)["rmse_mm"] == json.loads(out2)["rmse_mm"]


def test_the_tune_line_names_a_picked_start_and_its_loss():
    """`ehss tune` prints the spec's gains' loss as "loss before". Where a candidate start was
    picked, the line says which and what it scored, so 18.4 -> 0.026 is not read as the tuner's
    work when it began at 0.168 (tune_wfc's nested BSC start)."""
    from ehss_jax.cli import picked_start

    info = {"start": "nominal (bsc)", "start_losses": {"init": 18.3968, "nominal (bsc)": 0.167865}}
    assert picked_start(info) == "; began from the start nominal (bsc), 0.1679"
    assert picked_start({"start": "init", "start_losses": {"init": 18.4}}) == ""
    assert picked_start({}) == ""
