"""Gradient tuning: gradients against finite differences, loss decrease, determinism, unstable starts,
and the tuned-gains file going back into `ehss table`."""

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from ehss_jax import cli
from ehss_jax.experiments.spec import SpecError, parse_spec
from ehss_jax.experiments.gains import merge_gains_files
from ehss_jax.experiments.tune import make_batch, make_loss, make_runs, run_tune, tune_config
from ehss_jax.simulate import ENGINE_REVISION

GAINS = {"pid": ["kp", "ki", "kd"], "bsc": ["k1", "k2", "k3"], "wfc": ["k1", "k2s1", "k3s1", "kI", "gamma1", "G4"]}


def tune_text(ctrl, tune_extra="", head_extra="", gains=None, sensors="clean", duration=0.6, precision="float64",
              scenarios='["s30_050", "s30_050_load"]'):
    g = json.dumps(gains or GAINS[ctrl])
    given = {line.split("=")[0].strip() for line in tune_extra.splitlines() if "=" in line}
    defaults = "\n".join(f"{k} = {v}" for k, v in (("max_evals", 12), ("validation_n", 2), ("loss", '"rmse"'))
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
{defaults}
{tune_extra}
"""


def spec_and_cfg(text):
    spec = parse_spec(text)
    return spec, tune_config(spec)


# w/FC (ten gains, and the reverse-mode pass) takes about 30 s: with the slow checks
@pytest.mark.parametrize("ctrl", ["pid", "bsc", pytest.param("wfc", marks=pytest.mark.slow)])
def test_gradient_matches_central_differences(ctrl):
    """Forward-mode gradient of the batch loss against central differences in log-gain space
    (clean sensors and float64, so the loss is smooth at the scale of the difference step);
    for w/FC, whose specs take it in reverse mode, reverse mode through the checkpointed scan
    gives the same gradient."""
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
    if ctrl != "wfc":
        return  # the reverse pass is the same engine code for every controller; one check suffices
    rev_cfg = spec.config()._replace(checkpoint_every=20)
    r_loss = make_loss(spec, cfg, rev_cfg)
    g_rev = np.asarray(jax.jit(jax.grad(lambda p: r_loss(p, batch)[0]))(phi))
    np.testing.assert_allclose(g_rev, g_fwd, rtol=1e-6, atol=1e-9 * scale)


@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_each_runs_derivative_is_capped_at_its_log_sensitivity(mode):
    """Per-run contributions a_i exp(b_i . phi), whose log-sensitivity is exactly |b_i|: with a cap
    c each run's gradient is scaled to at most c times its value (rows with |b_i| > c shrink to
    c / |b_i|, the rest are their own), a NaN derivative counts as zero without touching the
    other runs, and with cap 0 the result is the plain gradient of the sum. Per-run copies of
    phi (reverse mode) and per-gain tangents (forward mode) give the same rows."""
    from ehss_jax.experiments.tune import TuneConfig, _capped_gradient

    a = np.array([0.3, 1.0, 2.0, 0.5])
    b = np.array([[1.0, -2.0, 0.5], [200.0, 10.0, 0.0], [0.0, 0.0, 3.0], [-40.0, 30.0, 0.0]])  # |b|: 2.3, 200, 3, 50
    phi = np.array([0.1, -0.2, 0.05])
    cfg = TuneConfig(controller="pid", gains=["kp", "ki", "kd"], mode=mode)

    def contrib(p):  # phi (3,) or one copy per run (4, 3)
        return jnp.asarray(a) * jnp.exp(jnp.sum(jnp.asarray(b) * p, axis=-1))

    v = a * np.exp(b @ phi)
    rows = v[:, None] * b  # each run's own gradient
    for cap in (0.0, 20.0, 60.0):
        scale = np.ones(4) if cap == 0 else np.minimum(1.0, cap / np.linalg.norm(b, axis=1))
        val, g = _capped_gradient(contrib, jnp.asarray(phi), 4, cfg, cap)
        assert float(val) == pytest.approx(v.sum(), rel=1e-12)
        np.testing.assert_allclose(np.asarray(g), (rows * scale[:, None]).sum(0), rtol=1e-10)
    assert np.linalg.norm(b[1]) > 60 and 20 < np.linalg.norm(b[3]) < 60  # run 1 capped at both caps, run 3 at 20 only

    def with_nan(p):  # run 2's derivative is NaN (sqrt at 0, times 0), its value finite
        z = jnp.sqrt(jnp.sum((p if p.ndim == 1 else p[2]) * 0.0))
        return contrib(p).at[2].add(z)
    _, g = _capped_gradient(with_nan, jnp.asarray(phi), 4, cfg, 0.0)
    np.testing.assert_allclose(np.asarray(g), rows[[0, 1, 3]].sum(0), rtol=1e-10)


def test_quantiser_noise_model():
    """The 1 um quantiser's error on a signal crossing thousands of levels is uniform, mean 0 and
    variance q^2/12 (Widrow); quantiser_as_noise adds that variance to the position noise and
    switches the quantiser off, leaving every other sensor setting as it was."""
    from ehss_jax.model.params import SENSOR_PRESETS
    from ehss_jax.model.sensors import quantise, quantiser_as_noise

    q = 1e-6
    y = np.linspace(0.0, 0.0123456, 200_001)  # about 12 000 levels, not commensurate with q
    e = np.asarray(quantise(jnp.asarray(y), q)) - y
    assert abs(e.mean()) < 0.01 * q and np.var(e) == pytest.approx(q * q / 12, rel=0.01)
    bench = SENSOR_PRESETS["bench"]._replace(pos_noise=3e-7)
    s = quantiser_as_noise(bench)
    assert float(s.pos_quant) == 0.0
    assert float(s.pos_noise) == pytest.approx(np.sqrt(3e-7 ** 2 + q * q / 12), rel=1e-12)
    assert s[2:] == bench[2:]


@pytest.mark.slow  # three programs of the opt-in noise model (tune.quantiser = "noise"): about 19 s
def test_noise_model_gradient_follows_the_quantised_loss():
    """With tune.quantiser = "noise" the gradient is the noise model's and the value the quantised
    loop's, what the forward pass gives (to rounding); that gradient matches central differences of
    the quantised loss at steps of 1e-2 log units (a scale where the quantiser's level crossings
    average out; below it the quantised loss is rough, benchmarks/RESULTS.md, session 17)."""
    from ehss_jax.experiments.tune import _grad_fn

    text = tune_text("pid", tune_extra='loss = "cvar"\nalpha = 0.5\nquantiser = "noise"\n',
                     head_extra="[sampling]\nn = 4\n[params.plant]\n"
                                "m = { dist = \"loguniform\", low = 30.0, high = 120.0 }",
                     sensors="bench", duration=1.0)
    spec, cfg = spec_and_cfg(text)
    assert cfg.quantiser == "noise" and cfg.method == "gradient"
    batch = make_batch(spec, spec.seed, spec.n_samples)
    f = jax.jit(lambda p: make_loss(spec, cfg, spec.config())(p, batch)[0])
    phi = jnp.log(jnp.array([cfg.init[n] for n in cfg.gains]))
    v, g = jax.jit(_grad_fn(spec, cfg, spec.config(), stability=False))(phi, batch, None)
    smooth = float(jax.jit(lambda p: make_runs(spec, cfg, spec.config())(p, batch, smooth=True)[1]["loss"])(phi))
    assert float(v) == pytest.approx(float(f(phi)), rel=1e-13)
    assert abs(smooth - float(f(phi))) > 1e-9 * abs(smooth)  # the model's own value is another number
    h = 1e-2
    fd = np.array([(float(f(phi.at[i].add(h))) - float(f(phi.at[i].add(-h)))) / (2 * h) for i in range(len(phi))])
    np.testing.assert_allclose(np.asarray(g), fd, rtol=0.02, atol=0.02 * np.abs(fd).max())


# validation_n = n: the held-out batch has the training batch's shape, so its loss is the same program
CVAR_PID = tune_text("pid", tune_extra='loss = "cvar"\nalpha = 0.5\nmax_evals = 40\nvalidation_n = 4\n'
                                       '[tune.init]\nkp = 60.0\nki = 20.0\nkd = 0.05',
                     head_extra="[sampling]\nn = 4\n[params.plant]\n"
                                "m = { dist = \"loguniform\", low = 30.0, high = 120.0 }",
                     sensors="bench", precision="float32")


def test_sub_batches_keep_every_needed_run_once():
    """plan_chunks, over random masks: m rows each, every needed run kept in exactly one
    sub-batch, nothing else kept, rows sorted and distinct within a sub-batch; one sub-batch
    (plan_rows's rows) whenever the needed runs fit, else ceil(needed / m)."""
    from ehss_jax.experiments.tune import plan_chunks, plan_rows

    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(2, 40))
        m = int(rng.integers(1, n))
        needed = rng.random(n) < rng.random()
        chunks = plan_chunks(needed, m)
        kept = np.zeros(n, int)
        for idx, keep in chunks:
            assert len(idx) == len(keep) == m and np.all(np.diff(idx) > 0)
            assert set(np.unique(keep)) <= {0.0, 1.0} and needed[idx[keep == 1]].all()
            np.add.at(kept, idx[keep == 1], 1)
        assert np.array_equal(kept, needed.astype(int))
        assert len(chunks) == max(1, -(-int(needed.sum()) // m))
        rows = plan_rows(needed, m)
        if rows is not None:
            assert np.array_equal(chunks[0][0], rows)


@pytest.fixture(scope="module")
def cvar_pid_run(tmp_path_factory):
    spec, cfg = spec_and_cfg(CVAR_PID)
    out = tmp_path_factory.mktemp("cvar_pid")
    return spec, cfg, run_tune(spec, cfg, out / "a", log=lambda s: None), out / "a"


def test_tuning_lowers_the_loss(cvar_pid_run):
    """A CVaR over 8 runs: each gradient comes from the 5-run sub-batch of its tail and
    overdriven runs (tail_gradient), charged 5/8 of a whole one."""
    spec, cfg, a, out = cvar_pid_run
    assert a["method"] == "gradient" and a["gradients"] >= 2
    assert a["gradient_rows"] == 5 and a["gradients_from_tail"] + a["gradients_whole_batch"] == a["gradients"]
    # each evaluation charged at its price: a forward pass 1, a gradient 5/8 of its nominal
    # price (1 + 3 tangents + 1 for the linearisation) from the tail, twice that where the needed
    # runs fill two sub-batches (plus a forward pass where none was kept to plan from); a
    # gradient of the pathwise field has no linearisation to pay for
    hist = pd.read_parquet(out / "history.parquet")
    c = a["grad_cost_nominal"]
    assert c == 5.0
    price = {"forward": (1.0,), **{kind: (5 / 8 * q, 10 / 8 * q, 1 + 10 / 8 * q)
                                   for kind, q in (("gradient", c), ("gradient_alt", c - 1))}}
    spent = np.diff(hist["evaluations"].to_numpy())
    for kind, e in zip(hist["kind"].to_numpy()[1:], spent):
        assert any(e == pytest.approx(q) for q in price[kind]), (kind, e)
    assert a["evaluations"] == pytest.approx(spent.sum())
    # the summary names the charge of the program whose time it measured: the tail's, 5/8 of c
    assert a["grad_cost_charged"] == pytest.approx(5 / 8 * c) and a["grad_cost_measured"] > 0
    assert (hist["kind"] == "gradient_alt").sum() == a["gradients_pathwise"]
    assert a["loss_after"] < 0.5 * a["loss_before"]
    assert a["validation_after"] < 0.5 * a["validation_before"]
    assert a["gains_after"]["kp"] > 60.0  # a weak P-loop needs more gain
    assert a["evaluations"] <= 40  # the budget holds, a gradient counted at its nominal price
    assert len(hist) == a["steps_run"] + 1 and np.isfinite(hist["train_loss"]).all()
    # every forward pass records its diverged runs (tune's forward program), and at the start
    # gains the count is the one the start row has from its own evaluation
    fwd = hist[hist["kind"] == "forward"]
    assert len(fwd) and np.isfinite(fwd["n_diverged"]).all() and (fwd["n_diverged"] >= 0).all()
    gain_cols = [c for c in hist.columns if c.startswith("gain.")]
    at_start = fwd[np.isclose(fwd[gain_cols], hist[gain_cols].iloc[:1], rtol=1e-12, atol=0).all(axis=1)]
    assert len(at_start) and (at_start["n_diverged"] == hist["n_diverged"].iloc[0]).all()
    assert hist["best_train_loss"].is_monotonic_decreasing
    assert hist["train_loss"].min() == pytest.approx(a["loss_after"], rel=1e-6)
    assert hist["val_loss"].notna().sum() >= 3


@pytest.mark.slow  # an opt-in option's own program (the batched forward pass) and a whole tuning run
def test_batched_trials_tune_plan_their_gradients_and_charge_each_point(cvar_pid_run, tmp_path):
    """tune.batch_trials on the CVaR PID spec: batched passes are made, the loss falls as in the
    plain run, a batched point plans its tail gradient like any other (no more whole-batch
    gradients than the plain run), and each point is charged one evaluation."""
    import copy

    spec, cfg, a, _ = cvar_pid_run
    cfg_b = copy.copy(cfg)
    cfg_b.batch_trials = True
    b = run_tune(spec, cfg_b, tmp_path / "b", log=lambda s: None)
    assert b["batch_trials"] and not a["batch_trials"] and a["batched_forward_passes"] == 0
    assert b["batched_forward_passes"] >= 1
    assert b["loss_after"] < 0.5 * b["loss_before"] and b["validation_after"] < 0.5 * b["validation_before"]
    assert b["gradients_whole_batch"] <= a["gradients_whole_batch"]
    hist = pd.read_parquet(tmp_path / "b" / "history.parquet")
    c = b["grad_cost_nominal"]
    price = {"forward": (1.0,), "gradient": (5 / 8 * c, c), "gradient_alt": (5 / 8 * (c - 1), c - 1)}
    for kind, e in zip(hist["kind"].to_numpy()[1:], np.diff(hist["evaluations"].to_numpy())):
        assert any(e == pytest.approx(q) for q in price[kind]), (kind, e)
    assert b["evaluations"] <= 40 and b["forward_passes"] == (hist["kind"] == "forward").sum()


def test_the_price_of_a_gradient_ignores_first_calls_and_disturbed_timings(monkeypatch):
    """grad_cost_measured's ratio, under a clock the two programs advance by known amounts: a
    first execution's one-off cost and one disturbed timing do not enter it."""
    from ehss_jax.experiments import tune

    clock = [0.0]
    monkeypatch.setattr(tune.time, "perf_counter", lambda: clock[0])
    costs = {"slow": iter([100.0, 7.0, 7.5, 30.0]), "fast": iter([50.0, 2.0, 9.0, 2.5])}

    def run(name):
        clock[0] += next(costs[name])
    assert tune._price_ratio(lambda: run("slow"), lambda: run("fast")) == pytest.approx(3.5)
    assert all(next(c, None) is None for c in costs.values())  # each ran exactly 1 + 3 times


@pytest.mark.slow  # a second tuning run, traced again: about 10 s
def test_tuning_is_reproducible(cvar_pid_run, tmp_path):
    spec, cfg, a, out = cvar_pid_run
    b = run_tune(spec, cfg, tmp_path / "b", log=lambda s: None)
    assert a["gains_after"] == b["gains_after"]  # same seed, same budget in evaluations: bit for bit
    pd.testing.assert_frame_equal(pd.read_parquet(out / "history.parquet").drop(columns="wall_s"),
                                  pd.read_parquet(tmp_path / "b" / "history.parquet").drop(columns="wall_s"))


# Adam (its gradient program: about 15 s) is with the slow checks; method gradient is make test's (above)
@pytest.mark.parametrize("method", [pytest.param("adam", marks=pytest.mark.slow), "nelder-mead", "cmaes", "random"])
def test_every_method_runs_the_same_problem(tmp_path, method):
    """Each method: the same outputs, its budget kept, never worse than the start on training."""
    spec, cfg = spec_and_cfg(tune_text("bsc", tune_extra=f'method = "{method}"\nmax_evals = 15\nsteps = 3'))
    info = run_tune(spec, cfg, tmp_path / method, log=lambda s: None)
    assert info["method"] == method and info["evaluations"] <= 15
    assert info["loss_after"] <= info["loss_before"]
    assert np.isfinite(info["validation_after"])
    hist = pd.read_parquet(tmp_path / method / "history.parquet")
    assert {"wall_s", "evaluations", "closed_loops", "train_loss", "val_loss", "gain.k1"} <= set(hist.columns)
    assert (hist["kind"] == "gradient").any() == (method == "adam")
    assert json.loads((tmp_path / method / "summary.json").read_text())["validation_after"] == info["validation_after"]


def test_an_auto_count_is_checked_again_at_the_tuned_gains(tmp_path):
    """With substeps = "auto" the start's count is certified at the start gains; the summary also
    carries the same probes' check at the tuned gains and that count (tests/test_accuracy.py
    checks the verdicts themselves), and the log says which."""
    text = tune_text("bsc", tune_extra='method = "nelder-mead"\nmax_evals = 10').replace("substeps = 5", 'substeps = "auto"')
    spec, cfg = spec_and_cfg(text)
    lines = []
    info = run_tune(spec, cfg, tmp_path, log=lines.append)
    after = info["accuracy_after"]
    assert after["substeps_by_controller"] == {"bsc": info["substeps"]} == info["accuracy"]["substeps_by_controller"]
    assert after["n_probes"] == info["accuracy"]["n_probes"] and after["tolerance_um"] == 1.0
    assert info["gains_after"] != info["gains_before"]  # the check ran at other gains than the start's
    assert [line for line in lines if line.startswith("accuracy check at the tuned gains: bsc at")]
    assert json.loads((tmp_path / "summary.json").read_text())["accuracy_after"] == after


def test_chatter_weight_charges_each_run_its_command_chatter():
    """With ``chatter_weight`` w a run's error is its RMSE plus w umax tanh(du_rms / umax), both computed
    here from the recorded trajectory (not from the engine's accumulators), and the CVaR ranks
    runs by that sum. A fixed BSC design (test_engine's, not the shipped gains) at 4x its k1
    limit-cycles inside the valve's range: there the term adds tenths of a millimetre, at the
    design itself a few micrometres."""
    from ehss_jax.simulate import TRAJ_FIELDS, row_key, simulate_jit

    w = 0.1
    text = tune_text("bsc", tune_extra=f'loss = "cvar"\nalpha = 0.5\nsaturation_weight = 0.0\nchatter_weight = {w}',
                     duration=1.5)
    spec, cfg = spec_and_cfg(text)
    batch = make_batch(spec, spec.seed, spec.n_samples)
    setup, sids, cids, seed = batch
    f_loss = jax.jit(make_loss(spec, cfg, spec.config()))
    rec = spec.config()._replace(record_every=1)
    base = {"k1": 160.0, "k2": 1.1e4, "k3": 560.0}  # tuned gains: all three, so phi sets them
    for fast in (False, True):
        gains = {**base, "k1": 4.0 * base["k1"] if fast else base["k1"]}
        err, chatter = [], []
        for i in range(len(sids)):
            row = jax.tree_util.tree_map(lambda x: x[i] if np.ndim(x) else x, setup)
            g = row.gains("bsc")._replace(**gains)
            tr = np.asarray(simulate_jit("bsc", g, row.params, row.scenario, row_key(seed, sids[i], cids[i]), rec,
                                         row.model).trajectory)
            col = {f: tr[:, j] for j, f in enumerate(TRAJ_FIELDS)}
            sel = col["t"] >= float(row.scenario.settle) - 1e-12
            rmse = 1e3 * np.sqrt(np.mean((col["x1d"] - col["y"])[sel] ** 2))
            du = np.diff(np.concatenate([[0.0], col["u"]]))[sel]
            umax = float(row.params.plant.umax)
            chatter.append(w * umax * np.tanh(np.sqrt(np.mean(du ** 2)) / umax))
            err.append(rmse + chatter[-1])
        phi = jnp.log(jnp.array([gains[n] for n in cfg.gains]))
        assert float(f_loss(phi, batch)[0]) == pytest.approx(max(err), rel=1e-9)  # the worst half of two runs
        assert (max(chatter) > 0.2) if fast else (max(chatter) < 0.01)


@pytest.mark.slow  # a 200-evaluation tuning run: about 65 s
def test_chattering_start_is_brought_back_on_every_plant(tmp_path, monkeypatch):
    """Gains 20x too high: on every plant of the batch the valve chatters between its limits
    (saturated over 85 % of the time) and the linearised loop grows. Within 200 evaluations,
    method gradient (stability-informed: an unstable run's gradient is its stabilising
    direction) brings every plant's loop back to a stable, unsaturated one with a tenth of the
    RMSE, with no divergence and never a NaN. (Before the stability-informed gradient it cut
    the RMSE by about 60 % and left the valve saturated 22 to 71 % of the time.) The budget was
    80 evaluations until session 33, where the stage-wise pressure clip changed this chattering
    start's path and 80 and 100 evaluations ended with the loops tracking but still unstable by
    the linearisation (growth 3.9 to 9.1 /s); so did 80 on the engine before it when nothing read
    the fields first (0.6 to 7.4 /s). 120 ended stable on the three paths tried (this test, and
    both engines without the read: growth -9.5 to -2.9 /s, RMSE 0.035 to 0.043 mm). On session 41's
    machine (another CPU: the path rounds otherwise) 120 ended tracking but unstable again, on the
    engine of session 40 as on session 41's (growth 3.1 to 7.8 /s on the eight plants), and 200
    ended stable with every other check here passing; the budget is 200 since.

    At this start, where every loop grows, the method's two fields as run_tune builds them
    differ: the second is the plain pathwise gradient of the same loss (jax.jacfwd of the
    batch's loss without the linearisation) and has its own price, 1 + 3 tangents against
    the informed field's 5 (read off the problem before the method runs, without charging it)."""
    from ehss_jax import stability
    from ehss_jax.experiments import optimisers

    # the held-out batch has the training batch's shape (its corners too): one loss program for both
    text = tune_text("pid", tune_extra="max_evals = 200\ncorners = true\nvalidation_n = 4\n"
                                       "validation_corners = true\n[tune.init]\n"
                                       "kp = 3e4\nki = 3e6\nkd = 30.0\n"
                                       "[tune.bounds]\nkp = [1.0, 1e7]\nki = [1.0, 1e9]\nkd = [1e-3, 1e4]",
                     head_extra="[sampling]\nn = 4\n[params.plant]\n"
                                "m = { dist = \"loguniform\", low = 30.0, high = 120.0 }", duration=1.0)
    spec, cfg = spec_and_cfg(text)
    batch = make_batch(spec, spec.seed, spec.n_samples)
    from ehss_jax.simulate import evaluate

    setup, sids, cids, seed = batch
    rows = (setup.gains("pid"), setup.params, setup.scenario, setup.model)

    @jax.jit
    def growth_of(*r):
        axes = jax.tree_util.tree_map(lambda a: 0 if np.ndim(a) else None, r)
        return jax.vmap(lambda *x: stability.loop_growth("pid", *x, spec.config()), in_axes=axes)(*r)

    @jax.jit  # the gains an argument: one program for the start and the result
    def metrics_of(g):
        return evaluate("pid", spec.config(), (g, *rows[1:]), sids, cids, seed).metrics

    def per_run(gains):
        g = jax.tree_util.tree_map(jnp.asarray, setup.gains("pid")._replace(**gains))
        m = metrics_of(g)
        growth = growth_of(g, *rows[1:])
        return np.asarray(m.diverged), np.asarray(m.rmse_mm), np.asarray(m.sat_frac), np.asarray(growth)

    _, r0, s0, g0 = per_run({k: cfg.init[k] for k in cfg.gains})
    assert np.all(s0 > 0.85) and np.all(g0 > 1.0 / spec.duration)  # a known chattering, unstable start
    seen, real = {}, optimisers.RUNNERS["gradient"]

    def spy(p, rng, settings):  # both fields at the start, uncharged, then the method itself
        phi = p.clip(p.phi0)
        seen["fields"] = [np.asarray(fg(phi, None)[1]) for fg in (p.fg, p.fg_alt)]
        seen["prices"] = (p.grad_cost, p.grad_cost_alt, p.grad_cost_of)
        return real(p, rng, settings)

    monkeypatch.setitem(optimisers.RUNNERS, "gradient", spy)
    info = run_tune(spec, cfg, tmp_path / "u", log=lambda s: None)
    informed, plain = seen["fields"]
    # the plain field, written out here: each run's (RMSE + overdrive^2) / n, its pathwise derivative
    # by jacfwd, capped at log_sensitivity_cap times its value (the default 50), summed
    tsetup, tsids, tcids, tseed = make_batch(spec, spec.seed, spec.n_samples, corners=True)
    umax = float(np.asarray(tsetup.params.plant.umax).ravel()[0])

    def contributions(p):
        g = tsetup.gains("pid")._replace(**{n: jnp.exp(p[i]) for i, n in enumerate(cfg.gains)})
        m = evaluate("pid", spec.config(), (g, tsetup.params, tsetup.scenario, tsetup.model), tsids, tcids, tseed).metrics
        r = jnp.where(m.diverged, cfg.diverge_penalty_mm, m.rmse_mm)
        over = jnp.where(m.diverged, 0.0, jnp.log1p(jnp.maximum(m.u_peak / umax - 1.0, 0.0)))
        return (r + cfg.saturation_weight * over ** 2) / r.shape[0]

    phi0 = jnp.log(jnp.array([cfg.init[n] for n in cfg.gains]))
    v = np.asarray(contributions(phi0))
    J = np.asarray(jax.jit(jax.jacfwd(contributions))(phi0))
    scale = np.minimum(1.0, 50.0 * np.abs(v) / np.linalg.norm(J, axis=1))
    assert cfg.log_sensitivity_cap == 50.0 and np.any(scale < 1.0)  # the default cap acts at this start
    ref = (J * scale[:, None]).sum(0)
    np.testing.assert_allclose(plain, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    assert np.linalg.norm(informed - ref) > 0.1 * np.linalg.norm(ref)  # the other field
    assert seen["prices"] == (5.0, 4.0, None)  # the RMSE loss: every run has a derivative, no tail plan
    assert info["gradient_rows"] == info["train_runs"]
    hist = pd.read_parquet(tmp_path / "u" / "history.parquet")
    assert np.isfinite(hist["train_loss"]).all() and all(np.isfinite(v) for v in info["gains_after"].values())
    assert np.isfinite(hist.loc[hist["kind"].str.startswith("gradient"), "grad_norm"]).all()
    d1, r1, s1, g1 = per_run(info["gains_after"])
    assert not np.any(d1)
    assert np.all(g1 < 1.0 / spec.duration)  # every plant's loop is stable
    assert np.all(s1 == 0.0) and np.all(r1 < 0.1 * r0)
    assert info["validation_after"] < 0.05 * info["validation_before"]


@pytest.mark.slow  # four gradient programs over a 2 s bench batch: about 25 s
def test_windowed_sensitivities():
    """A sensitivity window leaves the loss unchanged; a window as long as the horizon is the
    full gradient; from an oscillating start the windowed gradient is finite, more than an order
    smaller than the full one, and a short step against it lowers the true (full-horizon) loss."""
    text = tune_text("pid", tune_extra="[tune.init]\nkp = 1375.0\nki = 97000.0\nkd = 3.4",
                     head_extra="[sampling]\nn = 4\n[params.plant]\n"
                                "m = { dist = \"loguniform\", low = 30.0, high = 120.0 }\n"
                                "[params.friction]\nsigma0 = { dist = \"loguniform\", low = 1e4, high = 1e6 }",
                     sensors="bench", duration=2.0)
    spec, cfg = spec_and_cfg(text)
    batch = make_batch(spec, spec.seed, spec.n_samples)
    f_loss = make_loss(spec, cfg, spec.config())
    phi = jnp.log(jnp.array([cfg.init[n] for n in cfg.gains]))
    n = spec.n_steps
    value = jax.jit(lambda p, w: f_loss(p, batch, w)[0])
    grad = jax.jit(jax.jacfwd(lambda p, w: f_loss(p, batch, w)[0]))
    full = float(value(phi, None))
    assert float(value(phi, jnp.int32(50))) == full
    # (two compiled programs: equal to rounding)
    np.testing.assert_allclose(np.asarray(grad(phi, jnp.int32(n))), np.asarray(grad(phi, None)), rtol=1e-10)
    g_full = np.asarray(grad(phi, None))
    g_win = np.asarray(grad(phi, jnp.int32(100)))
    assert np.all(np.isfinite(g_win)) and np.linalg.norm(g_win) > 0
    # the full one grows with the horizon: 45 times the windowed one at this 2 s horizon and
    # 8000 times at 4 s (234 times at 2 s before the stage-wise pressure clip of session 33)
    assert np.linalg.norm(g_win) < 0.1 * np.linalg.norm(g_full)
    d = -g_win / np.linalg.norm(g_win)
    assert float(value(phi + 0.2 * d, None)) < full


def test_tuned_gains_file_round_trips_into_table(tmp_path, capsys):
    # the file's round trip does not depend on the method; a derivative-free one compiles no gradient
    spec, cfg = spec_and_cfg(tune_text("bsc", tune_extra='method = "nelder-mead"\nmax_evals = 8'))
    info = run_tune(spec, cfg, tmp_path / "t", log=lambda s: None)
    gains_file = tmp_path / "t" / "gains.json"
    data = json.loads(gains_file.read_text())
    assert set(data) == {"bsc", "_meta"} and data["bsc"]["k1"] == pytest.approx(info["gains_after"]["k1"])
    # gains tuned on one integrator are that integrator's: the file says which (ehss_jax.simulate)
    assert data["_meta"]["engine_revision"] == ENGINE_REVISION == info["engine_revision"]
    merged = merge_gains_files([gains_file])
    assert merged["_meta"]["controllers"]["bsc"]["engine_revision"] == ENGINE_REVISION
    out = tmp_path / "table.parquet"
    # 2 s, as the other tests that run the table: the same block programs, compiled once
    assert cli.main(["table", "--duration", "2", "--substeps", "3", "--gains", str(gains_file), "--out", str(out)]) == 0
    capsys.readouterr()
    df = pd.read_parquet(out)
    row = df[(df.scenario == "s30_050") & (df.controller == "bsc")].iloc[0]
    sets = [f"bsc.{k}={v!r}" for k, v in data["bsc"].items()]
    argv = ["simulate", "--controller", "bsc", "--scenario", "s30_050", "--duration", "2", "--seed", "0",
            "--substeps", "3"]  # the table's count (the auto check is test_accuracy's)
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
    ('method = "bfgs"', "allowed: gradient, adam, nelder-mead, cmaes, random"),
    ("budget_s = -5.0", "tune.budget_s = -5.0 is out of range"),
    ("sign_step = 3.0", "tune.sign_step = 3.0 is out of range"),
    ("pathwise_fallback = 1", "tune.pathwise_fallback: expected"),
    ("chatter_weight = -0.1", "tune.chatter_weight = -0.1 is out of range"),
    ("unstable_efolds = 0.0", "tune.unstable_efolds = 0.0 is out of range"),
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


def test_a_method_needs_a_budget():
    with pytest.raises(SpecError) as exc:
        spec_and_cfg(tune_text("pid").replace("max_evals = 12\n", ""))
    assert "tune.budget_s or tune.max_evals: method gradient needs a budget" in str(exc.value)


def test_zero_initial_gain_needs_an_init():
    with pytest.raises(SpecError) as exc:
        spec_and_cfg(tune_text("wfc", gains=["k1", "G1"]).replace("[tune]", "[gains.wfc]\nG1 = 0.0\n[tune]"))
    assert "positive initial value" in str(exc.value)


@pytest.mark.parametrize("argv,message", [
    (["--method", "bfgs"], "invalid choice: 'bfgs'"),
    (["--budget-s", "0"], "--budget-s = 0: must be > 0"),
    (["--max-evals", "-3"], "--max-evals = -3: must be > 0"),
])
def test_tune_cli_rejects_bad_options(tmp_path, capsys, argv, message):
    path = tmp_path / "t.toml"
    path.write_text(tune_text("pid"))
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        sys.exit(cli.main(["tune", str(path), "--out", str(out)] + argv))
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_better_candidate_start_is_taken_and_paid_for(tmp_path):
    """``starts``: each candidate start costs one evaluation; the method begins from the best."""
    from ehss_jax.experiments.gains import shipped_gains

    text = tune_text("pid", tune_extra='method = "random"\nmax_evals = 6\nstarts = ["nominal"]\n'
                                       "[tune.init]\nkp = 60.0\nki = 200.0\nkd = 0.05")
    spec, cfg = spec_and_cfg(text)
    assert cfg.starts == [("nominal", {n: shipped_gains("nominal")["pid"][n] for n in cfg.gains})]
    info = run_tune(spec, cfg, tmp_path / "s", log=lambda s: None)
    losses = info["start_losses"]
    assert set(losses) == {"init", "nominal"} and losses["nominal"] < losses["init"]
    assert info["start"] == "nominal" and info["loss_after"] <= losses["nominal"]
    assert info["evaluations"] <= 6
    assert losses["init"] == pytest.approx(info["loss_before"], rel=1e-12)


def test_a_bsc_design_is_a_wfc_start_through_the_nesting(tmp_path):
    """w/FC with BSC's k1 and k2, k3 (split over the summed parts) and its integral and adaptation
    gains at a tenth of their initial values (switched on a little): the start a BSC gains file
    gives a w/FC tuning."""
    f = tmp_path / "b.json"
    f.write_text(json.dumps({"bsc": {"k1": 150.0, "k2": 9000.0, "k3": 400.0}}))
    spec, cfg = spec_and_cfg(tune_text("wfc", tune_extra=f'starts = ["{f}"]'))
    (_, g), = cfg.starts
    w = spec.gains["wfc"]
    assert g["k1"] == 150.0
    assert g["k2s1"] + float(w.k2s2) == pytest.approx(9000.0) and g["k3s1"] + float(w.k3s2) == pytest.approx(400.0)
    for n in ("kI", "gamma1", "G4"):
        assert g[n] == pytest.approx(0.1 * cfg.init[n], rel=1e-12) and g[n] > cfg.bounds[n][0]


def test_a_shipped_sets_bsc_design_is_a_wfc_start_when_asked_for():
    """``{ gains = "nominal", from = "bsc" }``: the set's BSC design through the nesting, although
    the set holds w/FC gains too (the plain entry "nominal" gives those)."""
    from ehss_jax.experiments.gains import shipped_gains

    b = shipped_gains("nominal")["bsc"]
    extra = 'starts = ["nominal", { gains = "nominal", from = "bsc" }, { gains = "nominal", from = "wfc" }]'
    spec, cfg = spec_and_cfg(tune_text("wfc", tune_extra=extra))
    (l0, own), (l1, nested), (l2, own2) = cfg.starts
    assert l1 == "nominal (bsc)" and own2 == own
    assert own == {n: shipped_gains("nominal")["wfc"][n] for n in cfg.gains}
    w = spec.gains["wfc"]
    assert nested["k1"] == b["k1"]
    assert nested["k2s1"] + float(w.k2s2) == pytest.approx(b["k2"]) and nested["k3s1"] + float(w.k3s2) == pytest.approx(b["k3"])
    own_parts = [n for n in cfg.gains if n not in ("k1", "k2s1", "k2s2", "k3s1", "k3s2")]
    assert own_parts
    for n in own_parts:
        assert nested[n] == pytest.approx(0.1 * cfg.init[n], rel=1e-12)
    for bad, message in (('{ gains = "nominal", from = "pid" }', "from = 'pid': allowed 'wfc', 'bsc'"),
                         ('{ from = "bsc" }', "takes 'gains'"),
                         ('{ gains = "nominal", form = "bsc" }', "takes 'gains'"),
                         ('{ gains = 3, from = "bsc" }', "tune.starts\\[0\\].gains: expected a gains file")):
        with pytest.raises(SpecError, match=message):
            spec_and_cfg(tune_text("wfc", tune_extra=f"starts = [{bad}]"))
    with pytest.raises(SpecError, match="from = 'bsc': allowed 'pid'"):
        spec_and_cfg(tune_text("pid", tune_extra='starts = [{ gains = "nominal", from = "bsc" }]'))


@pytest.mark.parametrize("starts,message", [('["missing.json"]', "tune.starts\\[0\\].*does not exist"),
                                            ("[3]", "tune.starts\\[0\\]"),
                                            ('"nominal"', "tune.starts")])
def test_bad_starts_are_named(tmp_path, starts, message):
    with pytest.raises(SpecError, match=message):
        spec_and_cfg(tune_text("pid", tune_extra=f"starts = {starts}"))


def test_a_start_file_without_the_controller_is_refused(tmp_path):
    f = tmp_path / "p.json"
    f.write_text(json.dumps({"pid": {"kp": 100.0}}))
    with pytest.raises(SpecError, match="no bsc gains"):
        spec_and_cfg(tune_text("bsc", tune_extra=f'starts = ["{f}"]'))


def test_method_none_scores_a_gains_file_as_the_spec_would_and_keeps_its_provenance(tmp_path, capsys):
    """``ehss tune --method none --gains F`` tunes nothing: it scores F's gains on the spec's own
    training and validation plants, exactly as a spec that sets those gains itself would be
    scored, returns them bit for bit, and records where they came from (make robust-gains
    lists the shipped gains scored this way first, so that a rerun replaces them only where it
    validates better)."""
    from ehss_jax.experiments.gains import paper

    # a design unlike the spec's default one, with digits that exp(log(g)) does not return exactly
    base = paper().bsc
    given = {"k1": base.k1 * 1.37 + 0.123456789, "k2": base.k2 * 0.71 + 1e-7, "k3": base.k3 * 1.9 + 3.3e-9}
    origin = {"procedure": "ehss tune somewhere --method gradient", "seed": 99, "date": "2026-01-02"}
    f = tmp_path / "given.json"
    f.write_text(json.dumps({"bsc": given, "_meta": {"controllers": {"bsc": origin}}}))
    # candidate starts are ignored by method none: it scores the start it was given
    extra = 'saturation_weight = 0.0\nstarts = ["nominal"]'
    spec_file = tmp_path / "t.toml"
    spec_file.write_text(tune_text("bsc", tune_extra=extra))
    out = tmp_path / "none"
    assert cli.main(["tune", str(spec_file), "--method", "none", "--gains", str(f), "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    data = json.loads((out / "gains.json").read_text())
    assert data["bsc"] == {**data["bsc"], **given}  # bit for bit
    assert summary["method"] == "none" and summary["evaluations"] == 1.0 and summary["start"] == "init"
    assert summary["loss_after"] == summary["loss_before"] and summary["validation_after"] == summary["validation_before"]
    assert summary["start_provenance"] == {"gains_file": str(f), **origin}
    assert data["_meta"]["start_provenance"]["seed"] == 99
    assert merge_gains_files([out / "gains.json"])["_meta"]["controllers"]["bsc"]["start_provenance"]["seed"] == 99
    # the same design given by the spec's own gains table: the same validation loss, to the bit
    # (and method none needs no budget: it spends one evaluation)
    table = "[gains.bsc]\n" + "\n".join(f"{k} = {v!r}" for k, v in given.items())
    spec, cfg = spec_and_cfg(tune_text("bsc", tune_extra=extra + '\nmethod = "none"', head_extra=table)
                             .replace("max_evals = 12\n", ""))
    assert cfg.max_evals is None and cfg.budget_s is None
    own = run_tune(spec, cfg, tmp_path / "own", log=lambda s: None)
    assert own["validation_after"] == summary["validation_after"]
    # and not that of the spec's default design (so the comparison above can fail)
    spec0, cfg0 = spec_and_cfg(tune_text("bsc", tune_extra=extra))
    val = make_batch(spec0, spec0.seed + 1_000_003, cfg0.validation_n)
    v0 = float(jax.jit(make_loss(spec0, cfg0, spec0.config()))(jnp.log(jnp.array([cfg0.init[n] for n in cfg0.gains])),
                                                                val)[0])
    assert abs(v0 - summary["validation_after"]) > 1e-3 * v0
    # a gains file without the tuned controller is refused before anything runs
    g = tmp_path / "pid_only.json"
    g.write_text(json.dumps({"pid": {"kp": 500.0}}))
    assert cli.main(["tune", str(spec_file), "--method", "none", "--gains", str(g), "--out", str(tmp_path / "x")]) == 2
    assert "no bsc gains to start from" in capsys.readouterr().err and not (tmp_path / "x").exists()
