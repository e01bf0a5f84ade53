"""Gradient tuning: gradients against finite differences, loss decrease, determinism, unstable starts,
and the tuned-gains file going back into `ehss table`."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from ehss_jax import cli
from ehss_jax.experiments.spec import SpecError, parse_spec
from ehss_jax.experiments.tune import make_batch, make_loss, run_tune, tune_config

GAINS = {"pid": ["kp", "ki", "kd"], "bsc": ["k1", "k2", "k3"], "wfc": ["k1", "k2s1", "k3s1", "kI", "gamma1", "G4"]}


def tune_text(ctrl, tune_extra="", head_extra="", gains=None, sensors="clean", duration=0.6, precision="float64",
              scenarios='["s30_050", "s30_050_load"]'):
    g = json.dumps(gains or GAINS[ctrl])
    given = {line.split("=")[0].strip() for line in tune_extra.splitlines() if "=" in line}
    defaults = "\n".join(f"{k} = {v}" for k, v in (("steps", 6), ("eval_every", 2), ("validation_n", 2))
                         if k not in given)
    return f"""
name = "t_{ctrl}"
seed = 3
precision = "{precision}"
duration = {duration}
settle = 0.2
substeps = 5
sensors = "{sensors}"
controllers = ["{ctrl}"]
scenarios = {scenarios}
{head_extra}
[tune]
gains = {g}
loss = "rmse"
{defaults}
{tune_extra}
"""


def spec_and_cfg(text):
    spec = parse_spec(text)
    return spec, tune_config(spec)


@pytest.mark.parametrize("ctrl", ["pid", "bsc", "wfc"])
def test_gradient_matches_central_differences(ctrl):
    """Forward-mode gradient of the batch loss against central differences in log-gain space
    (clean sensors and float64, so the loss is smooth at the scale of the difference step);
    reverse mode through the checkpointed scan gives the same gradient."""
    spec, cfg = spec_and_cfg(tune_text(ctrl, head_extra="[sampling]\nn = 2\n[params.plant]\n"
                                             "m = { dist = \"uniform\", low = 30.0, high = 60.0 }"))
    batch = make_batch(spec, spec.seed, spec.n_samples)
    f_loss = make_loss(spec, cfg, spec.config())
    phi = jnp.log(jnp.array([cfg.init[n] for n in cfg.gains]))
    f = jax.jit(lambda p: f_loss(p, batch)[0])
    g_fwd = np.asarray(jax.jit(jax.jacfwd(lambda p: f_loss(p, batch)[0]))(phi))
    eps = 1e-5
    fd = np.array([(float(f(phi.at[i].add(eps))) - float(f(phi.at[i].add(-eps)))) / (2 * eps)
                   for i in range(len(phi))])
    scale = np.max(np.abs(fd))
    assert scale > 0
    np.testing.assert_allclose(g_fwd, fd, rtol=2e-3, atol=2e-3 * scale)
    rev_cfg = spec.config()._replace(checkpoint_every=20)
    r_loss = make_loss(spec, cfg, rev_cfg)
    g_rev = np.asarray(jax.jit(jax.grad(lambda p: r_loss(p, batch)[0]))(phi))
    np.testing.assert_allclose(g_rev, g_fwd, rtol=1e-6, atol=1e-9 * scale)


def test_tuning_lowers_the_loss_and_is_reproducible(tmp_path):
    text = tune_text("pid", tune_extra='learning_rate = 0.3\nschedule = "constant"\nsteps = 12\n'
                                        "[tune.init]\nkp = 60.0\nki = 20.0\nkd = 0.05",
                     sensors="bench", precision="float32")
    spec, cfg = spec_and_cfg(text)
    a = run_tune(spec, cfg, tmp_path / "a", log=lambda s: None)
    assert a["loss_after"] < 0.5 * a["loss_before"]
    assert a["validation_after"] < 0.5 * a["validation_before"]
    assert a["gains_after"]["kp"] > 60.0  # a weak P-loop needs more gain
    hist = pd.read_parquet(tmp_path / "a" / "history.parquet")
    assert len(hist) == a["steps_run"] + 1 and np.isfinite(hist["train_loss"]).all()
    assert hist["val_loss"].notna().sum() >= 6
    b = run_tune(spec, cfg, tmp_path / "b", log=lambda s: None)
    assert a["gains_after"] == b["gains_after"]  # same seed, same gains, bit for bit


def test_unstable_start_gives_no_nan(tmp_path):
    """Huge PID gains (a violently oscillating, saturating loop) and a scenario that drives the
    piston out of its stroke (a diverged run in every batch): penalised, never NaN, in both modes."""
    text = tune_text("pid", tune_extra="steps = 4\n[tune.init]\nkp = 1e6\nki = 1e8\nkd = 1e3\n"
                                       "[tune.bounds]\nkp = [1.0, 1e7]\nki = [1.0, 1e9]\nkd = [1e-3, 1e4]",
                     scenarios='["s30_050", { id = "far", amp = 1.0, freq = 0.5 }]')
    spec, cfg = spec_and_cfg(text)
    info = run_tune(spec, cfg, tmp_path / "u", log=lambda s: None)
    hist = pd.read_parquet(tmp_path / "u" / "history.parquet")
    assert (hist["n_diverged"] > 0).all()
    assert info["loss_before"] > 50.0  # the penalty of the diverged run dominates
    assert np.isfinite(hist["train_loss"]).all() and np.isfinite(hist["grad_norm"].iloc[1:]).all()
    assert all(np.isfinite(v) for v in info["gains_after"].values())
    # forward mode is the tuner's own step: its gradient had no non-finite entry to drop
    assert (hist["grad_nonfinite"].iloc[1:] == 0).all()
    # and reverse mode through the checkpointed scan, taken here directly
    spec2, cfg2 = spec_and_cfg(text.replace('loss = "rmse"', 'loss = "rmse"\nmode = "reverse"'))
    batch = make_batch(spec2, spec2.seed, spec2.n_samples)
    f_loss = make_loss(spec2, cfg2, spec2.config()._replace(checkpoint_every=cfg2.checkpoint_every))
    phi = jnp.log(jnp.array([cfg2.init[n] for n in cfg2.gains]))
    assert np.all(np.isfinite(np.asarray(jax.grad(lambda p: f_loss(p, batch)[0])(phi))))


def test_tuned_gains_file_round_trips_into_table(tmp_path, capsys):
    spec, cfg = spec_and_cfg(tune_text("bsc", tune_extra="steps = 2"))
    info = run_tune(spec, cfg, tmp_path / "t", log=lambda s: None)
    gains_file = tmp_path / "t" / "gains.json"
    data = json.loads(gains_file.read_text())
    assert set(data) == {"bsc", "_meta"} and data["bsc"]["k1"] == pytest.approx(info["gains_after"]["k1"])
    out = tmp_path / "table.parquet"
    # 2 s, as the other tests that run the table: the same block programs, compiled once
    assert cli.main(["table", "--duration", "2", "--gains", str(gains_file), "--out", str(out)]) == 0
    capsys.readouterr()
    df = pd.read_parquet(out)
    row = df[(df.scenario == "s30_050") & (df.controller == "bsc")].iloc[0]
    sets = [f"bsc.{k}={v!r}" for k, v in data["bsc"].items()]
    argv = ["simulate", "--controller", "bsc", "--scenario", "s30_050", "--duration", "2", "--seed", "0"]
    assert cli.main(argv + sum((["--set", s] for s in sets), [])) == 0
    direct = json.loads(capsys.readouterr().out)
    # simulate draws the table row's noise, but a single run's program rounds differently from a
    # block of rows under the 1 um quantiser: compare loosely, but tightly enough that default gains
    # (different k1, k2, k3) would fail
    assert row["rmse_mm"] == pytest.approx(direct["rmse_mm"], rel=0.2)


@pytest.mark.parametrize("extra,message", [
    ('gains = ["kq"]', "unknown pid gain 'kq'"),
    ('loss = "huber"', "allowed: mse, rmse, cvar"),
    ("alpha = 1.5", "tune.alpha = 1.5 is out of range"),
    ("learning_rate = 0.0", "tune.learning_rate"),
    ('mode = "backward"', "allowed: forward, reverse"),
    ("[tune.bounds]\nkp = [10.0, 1.0]", "need 0 < low < high"),
    ("[tune.init]\nkd = 0.0", "tune.init.kd"),
    ("stepz = 3", "did you mean 'steps'"),
])
def test_bad_tune_spec(extra, message):
    text = tune_text("pid")
    if extra.startswith("gains"):
        text = text.replace('gains = ["kp", "ki", "kd"]', extra)
    elif extra.startswith("loss"):
        text = text.replace('loss = "rmse"', extra)
    else:
        text += extra + "\n"
    with pytest.raises(SpecError) as exc:
        spec_and_cfg(text)
    assert message in str(exc.value)


def test_zero_initial_gain_needs_an_init():
    with pytest.raises(SpecError) as exc:
        spec_and_cfg(tune_text("wfc", gains=["k1", "G1"]).replace("[tune]", "[gains.wfc]\nG1 = 0.0\n[tune]"))
    assert "positive initial value" in str(exc.value)
