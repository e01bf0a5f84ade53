"""``ehss identify``: the fit against known truths, its confidence, its failure modes and its files.

The references are independent of the fit: synthetic logs from drawn truths (the engine's
substep at 10 substeps, the fit uses 4), central finite differences for the Jacobian, an
ordinary least-squares regression written here, and exact collinearity (B and sigma2 act
only as their sum) for the near-singular direction.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from ehss_jax import cli
from ehss_jax.experiments import identify as idm
from ehss_jax.experiments.gains import paper
from ehss_jax.experiments.rig_log import read_log, write_log
from ehss_jax.experiments.spec import load_spec
from ehss_jax.experiments.worst import uncertain_box
from ehss_jax.model.params import ParamError, apply_overrides, cast, flatten, replace_path

ROOT = Path(__file__).resolve().parents[1]
LOG_S = 2.0  # short logs keep the suite fast; the benchmark fits 10 s ones


def _log(truth, seed, duration=LOG_S, pressures=True):
    d = idm.synth_log(truth, duration=duration, seed=seed)
    return SimpleNamespace(t=d["t"], u=d["u"], y=d["y"], rate=1000.0, P1=d["P1"] if pressures else None,
                           P2=d["P2"] if pressures else None)


def _truths(n, seed):
    """Truths inside sweeps/monte_carlo.toml's box for the default set (Fs by the box's ratio), bench
    sensors with the box's noise levels; the fields not identified stay nominal."""
    box = uncertain_box(load_spec(ROOT / "sweeps" / "monte_carlo.toml"))
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        val = {p: float(v[0]) for p, v in box.values(rng.uniform(size=(1, len(box.paths)))).items()}
        val["friction.Fs"] = val["friction.Fc"] * val["friction.Fs_ratio"]
        truth = paper()
        for p in (*idm.DEFAULT_PARAMS, "sensors.pos_noise", "sensors.p_noise"):
            truth = replace_path(truth, p, val[p])
        out.append((truth, {p: val[p] for p in idm.DEFAULT_PARAMS}))
    return out


@pytest.fixture(scope="module")
def calibration_fits():
    return [(tv, idm.identify(_log(truth, 500 + i), paper())) for i, (truth, tv) in enumerate(_truths(3, 7))]


@pytest.mark.slow  # its fixture fits three logs from drawn truths: about 40 s
def test_identified_values_lie_within_their_standard_errors(calibration_fits):
    """Issue 14's criteria on a small set: >= 95 % within 3 SE (here: at most one miss), median
    |error| / SE in [0.3, 3]; and most values are identified, so the check is not vacuous."""
    z, n_all = [], 0
    for tv, fit in calibration_fits:
        for n, v, se, ok in zip(fit.names, fit.value, fit.log_se, fit.identified):
            n_all += 1
            if ok:
                z.append(abs(math.log(v / tv[n])) / se)
    z = np.array(z)
    assert len(z) >= 12, f"only {len(z)} of {n_all} parameter values identified"
    assert np.sum(z > 3.0) <= 1, f"|z| = {np.round(np.sort(z)[-4:], 2)}"
    assert 0.3 <= np.median(z) <= 3.0, f"median |z| = {np.median(z):.3g}"


@pytest.mark.slow  # shares the three fits
def test_fit_explains_the_log_to_its_noise(calibration_fits):
    """Where the fit says it is adequate, the residual is the sensor's: quantisation (1 um / sqrt 12)
    plus the drawn noise, not a misfit; where not, nothing is reported as identified."""
    adequate = [fit for _, fit in calibration_fits if fit.adequate]
    assert len(adequate) >= 2
    for _, fit in calibration_fits:
        if not fit.adequate:
            assert not fit.identified.any()
    for fit in adequate:
        assert fit.rmse_y < 3e-6
        assert fit.whiteness < 0.2
        assert fit.continuity_max < 1e-4  # the windows join into one trajectory
        assert abs(fit.rmse_y - np.sqrt(np.mean((fit.y - fit.y_sim) ** 2))) < 1e-12


def test_jacobian_blocks_match_finite_differences():
    """The forward-mode window Jacobians against central differences of the same residuals."""
    setup = paper()
    log = _log(apply_overrides(setup, ["friction.Fc=70", "friction.Fs=95"]), 3, duration=0.2)
    names = ("plant.beta", "friction.Fc", "friction.sigma0")
    W, N = 50, 4
    u_w = jnp.asarray(log.u[: W * N].reshape(N, W))
    y_w = jnp.asarray(log.y[: W * N].reshape(N, W))
    P_w = jnp.asarray(np.stack([log.P1, log.P2], 1)[: W * N].reshape(N, W, 2))
    t0s = jnp.asarray(log.t[: W * N : W])
    base = cast(setup, jnp.float64)
    theta = jnp.log(jnp.array([8e8, 60.0, 2e5]))
    S = jnp.asarray(idm._guess_states(log.t[: W * N], log.u[: W * N], log.y[: W * N],
                                      np.stack([log.P1, log.P2], 1)[: W * N], W, N, setup, 1e-3))
    args = (base, u_w, t0s, y_w, P_w, jnp.float64(1e-3), jnp.float64(1e6), jnp.float64(1e-4))
    kw = dict(names=names, substeps=4, has_p=True)
    r, s_end, Jr, Js = idm._blocks(theta, S, *args, **kw)
    eps = 1e-6
    for k in range(len(names) + 6):
        dth = jnp.zeros(len(names)).at[k].set(eps) if k < len(names) else jnp.zeros(len(names))
        dS = jnp.zeros_like(S).at[:, k - len(names)].set(eps) if k >= len(names) else jnp.zeros_like(S)
        rp, sp = idm._residuals(theta + dth, S + dS, *args, **kw)
        rm, sm = idm._residuals(theta - dth, S - dS, *args, **kw)
        fd_r = (rp - rm) / (2 * eps)
        fd_s = (sp - sm) / (2 * eps)
        scale_r = float(jnp.max(jnp.abs(fd_r))) + 1e-3
        assert float(jnp.max(jnp.abs(Jr[:, :, k] - fd_r))) <= 1e-4 * scale_r, k
        scale_s = float(jnp.max(jnp.abs(fd_s))) + 1e-6
        assert float(jnp.max(jnp.abs(Js[:, :, k] - fd_s))) <= 1e-4 * scale_s, k


def test_regression_start_recovers_the_force_balance():
    """On a clean log the equation-error start finds m, B and Fc (an ordinary least-squares
    problem checked here against the truth, not against the fit)."""
    truth = apply_overrides(paper(), ["plant.m=120", "plant.B=3000", "friction.Fc=150", "friction.Fs=200", "friction.sigma0=1e6"])
    truth = truth._replace(sensors=truth.sensors._replace(pos_quant=0.0, p_noise=0.0))
    d = idm.synth_log(truth, duration=LOG_S, seed=1)
    st = idm.regression_start(paper(), idm.DEFAULT_PARAMS, d["t"], d["u"], d["y"],
                              np.stack([d["P1"], d["P2"]], 1), 1000.0)
    f = flatten(st)
    assert float(f["plant.m"]) == pytest.approx(120.0, rel=0.1)
    assert float(f["plant.B"]) == pytest.approx(3000.0, rel=0.1)
    assert float(f["friction.Fc"]) == pytest.approx(150.0, rel=0.25)
    # without pressures there is no regression: the guesses stay
    assert idm.regression_start(paper(), idm.DEFAULT_PARAMS, d["t"], d["u"], d["y"], None, 1000.0) == paper()


@pytest.mark.slow  # a three-parameter fit of its own: about 14 s
def test_collinear_pair_is_named_not_reported():
    """B and sigma2 only act as their sum B + sigma2: both get a large standard error, neither is
    in the file's set, and the near-singular direction names both. Their sum is still pinned."""
    truth = apply_overrides(paper(), ["plant.B=4000", "friction.sigma2=3000"])
    start = apply_overrides(paper(), ["plant.B=3000", "friction.sigma2=2000"])
    fit = idm.identify(_log(truth, 11), start, ("plant.beta", "plant.B", "friction.sigma2"))
    assert list(fit.identified) == [True, False, False]  # beta, which the pair does not touch, is pinned
    assert fit.weak and set(fit.weak[0][1]) == {"plant.B", "friction.sigma2"}
    assert fit.value[1:].sum() == pytest.approx(7000.0, rel=1e-3)
    assert abs(math.log(fit.value[0] / 7e8)) <= 4 * fit.log_se[0]
    res = idm.result_dict(fit, SimpleNamespace(rate=1000.0, t=fit.t, source="x", sha256=""))
    assert "plant.B" not in res["set"] and "friction.sigma2" not in res["set"]
    assert set(res["unidentified"]) == {"plant.B", "friction.sigma2"}
    assert res["params"]["plant.B"]["value"] is None and res["params"]["plant.B"]["se"] is None
    # a robust design must cover what the data leave open: a decade either way of the guess
    assert res["box"]["plant.B"] == pytest.approx([300.0, 30000.0])


@pytest.mark.slow  # two fits, one of them to 20 iterations: about 22 s
def test_a_model_that_cannot_explain_the_log_reports_nothing():
    """An unmodelled 300 N, 3 Hz load: the residual is smooth, the fit is flagged inadequate, and no
    parameter is reported as identified (however small its standard error)."""
    truth = apply_overrides(paper(), ["load.sin_amp=300", "load.sin_freq=3"])
    fit = idm.identify(_log(truth, 12), paper(), ("plant.beta", "plant.m"), max_iter=20)
    assert not fit.adequate and fit.whiteness > 0.5
    assert not fit.identified.any()
    # the same fit on the log without the load is adequate and identifies both
    fit = idm.identify(_log(paper(), 12), apply_overrides(paper(), ["plant.beta=5e8", "plant.m=60"]),
                       ("plant.beta", "plant.m"))
    assert fit.adequate and fit.identified.all()
    assert fit.value == pytest.approx([7e8, 40.0], rel=5 * fit.log_se.max())


def test_synth_log_is_the_documented_experiment():
    """Quantised position, saturated command, and the shipped sample log is what its documented
    truth and seed produce."""
    truth_file = ROOT / "sweeps" / "sample_log_truth.json"
    setup = apply_overrides(paper(), [f"@{truth_file}"])
    d = idm.synth_log(setup, duration=10.0, seed=2026)
    shipped = read_log(ROOT / "sweeps" / "sample_log.parquet")
    assert shipped.rate == pytest.approx(1000.0)
    np.testing.assert_array_equal(shipped.t, d["t"])
    np.testing.assert_allclose(shipped.u, d["u"], atol=1e-6 * 200 + 1e-9)  # one quantum of y times kp
    assert np.mean(np.abs(shipped.y - d["y"]) > 1e-12) < 0.01  # a rounding tie may land on the other quantum
    np.testing.assert_allclose(shipped.P1, d["P1"], rtol=1e-6, atol=1.0)
    q = float(setup.sensors.pos_quant)
    assert np.allclose(np.round(d["y"] / q) * q, d["y"], atol=1e-12)
    assert np.max(np.abs(d["u"])) <= float(setup.plant.umax)
    r = idm.excitation_reference(d["t"], idm.Excitation(), 10.0)
    assert np.max(np.abs(r)) < float(setup.plant.stroke)
    ramp = np.diff(r[4001:6999]) * 1000.0
    assert set(np.round(np.abs(ramp), 6)) == set(idm.Excitation().ramp_speeds)


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """One CLI run on a short log of a collinear-free 3-parameter problem."""
    d = tmp_path_factory.mktemp("ident")
    truth = apply_overrides(paper(), ["plant.beta=5e8", "plant.m=90", "friction.Fc=120", "friction.Fs=150"])
    log = idm.synth_log(truth, duration=LOG_S, seed=4)
    write_log(d / "rig.csv", log["t"], log["u"], log["y"], log["P1"], log["P2"])
    out = d / "out"
    rc = cli.main(["identify", str(d / "rig.csv"), "--params", "plant.beta,plant.m,friction.Fc", "--set",
                   "friction.Fs=150", "--out", str(out), "--quiet"])
    return d, out, rc


def test_cli_writes_a_usable_result(cli_run, capsys):
    d, out, rc = cli_run
    assert rc == 0
    res = json.loads((out / "identified.json").read_text())
    for n, true in (("plant.beta", 5e8), ("plant.m", 90.0), ("friction.Fc", 120.0)):
        q = res["params"][n]
        assert q["identified"]
        assert abs(math.log(q["value"] / true)) <= 4 * q["rel_se"] + 1e-9
        assert res["set"][n] == q["value"]
        assert res["set"][f"model.{n}"] == q["value"]  # and the controllers are designed on it
    assert res["set"]["friction.Fs"] == 150.0  # the given value travels with the file
    frame = pd.read_parquet(out / "fit.parquet")
    assert {"t", "u", "y", "y_sim", "y_res", "P1", "P1_sim", "P2_sim"} <= set(frame.columns)
    assert len(frame) == res["data"]["samples_used"]
    # the written specs load, and their box holds the identified values
    sweep = load_spec(out / "identified_sweep.toml")
    assert sweep.controllers == ["pid", "bsc", "wfc"]
    for c in ("pid", "bsc", "wfc"):
        tune = load_spec(out / f"identified_tune_{c}.toml")
        assert tune.controllers == [c] and tune.tune is not None
    bx = uncertain_box(sweep)
    for p, lo, hi in zip(bx.paths, bx.lo, bx.hi):
        assert lo <= res["params"][p]["value"] <= hi
    # --set @identified.json reproduces the identified plant
    setup = apply_overrides(paper(), [f"@{out / 'identified.json'}"])
    assert float(setup.plant.m) == res["params"]["plant.m"]["value"]
    assert float(setup.model.plant.m) == res["params"]["plant.m"]["value"]
    assert sweep.fixed["model.friction.Fc"] == res["params"]["friction.Fc"]["value"]


def test_report_has_an_identification_section(cli_run, tmp_path):
    from ehss_jax.report import build_report, classify

    _, out, _ = cli_run
    assert classify(out)[0] == "identify"
    page = build_report([out], tmp_path / "rep").read_text()
    assert 'id="identification"' in page and "plant.beta" in page
    assert (tmp_path / "rep" / "ident_fit_out.png").is_file()


@pytest.mark.parametrize("argv, needle", [
    (["--params", "plant.stroke"], "plant.stroke' cannot be identified"),
    (["--params", "plant.beta,plant.beta"], "names plant.beta twice"),
    (["--params", "plant.Ct", "--set", "plant.Ct=0"], "give a positive first guess"),
    (["--window-s", "0"], "--window-s = 0 is out of range"),
    (["--max-rel-se", "-1"], "--max-rel-se = -1 is out of range"),
    (["--set", "plant.bta=1"], "unknown field 'plant.bta'"),
])
def test_bad_arguments_exit_2_and_write_nothing(tmp_path, capsys, argv, needle):
    d = tmp_path
    t = np.arange(1000) / 1000.0
    write_log(d / "ok.csv", t, np.sin(t), 1e-3 * np.sin(t))
    out = d / "out"
    assert cli.main(["identify", str(d / "ok.csv"), "--out", str(out), *argv]) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()


def test_bad_log_exits_2_naming_the_column(tmp_path, capsys):
    t = np.arange(1000) / 1000.0
    y = 1e-3 * np.sin(t)
    y[17] = np.nan
    write_log(tmp_path / "bad.csv", t, np.sin(t), y)
    assert cli.main(["identify", str(tmp_path / "bad.csv"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "y" in err and "row 17" in err
    assert not (tmp_path / "out").exists()


def test_set_file_errors_name_the_file(tmp_path):
    f = tmp_path / "s.json"
    f.write_text('{"set": {"plant.m": "heavy"}}')
    with pytest.raises(ParamError, match="s.json"):
        apply_overrides(paper(), [f"@{f}"])
    with pytest.raises(ParamError, match="does not exist"):
        apply_overrides(paper(), [f"@{tmp_path / 'none.json'}"])
    f.write_text('{"plant.m": 75.0}')  # a bare object works too; later items win
    assert float(apply_overrides(paper(), [f"@{f}", "plant.m=80"]).plant.m) == 80.0
    assert float(apply_overrides(paper(), [f"@{f}"]).plant.m) == 75.0


def test_cli_default_set_is_the_library_default():
    assert cli.IDENTIFY_DEFAULT == idm.DEFAULT_PARAMS


@pytest.mark.slow  # a fit of its own from position alone: about 19 s
def test_position_alone_identifies_the_hydraulics():
    """Without pressure sensors (no regression start, position residuals only) beta and m still
    come out, within their standard errors, from a wrong first guess."""
    truth = apply_overrides(paper(), ["plant.beta=9e8", "plant.m=70"])
    fit = idm.identify(_log(truth, 21, pressures=False), paper(), ("plant.beta", "plant.m"))
    assert fit.adequate and fit.identified.all() and fit.P is None and fit.sigma_p is None
    z = np.abs(np.log(fit.value / np.array([9e8, 70.0]))) / fit.log_se
    assert np.all(z <= 4.0), z
