"""Closed-loop engine properties: batching, precision, derivatives, projection, gradients, divergence."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ehss_jax as E
import ehss_jax.model.params  # noqa: F401  (E.model.params)
from ehss_jax.model import design_model as dm
from ehss_jax.model.controllers import wfc
from ehss_jax.model.params import SENSOR_PRESETS, Model, WFCGains
from ehss_jax.simulate import TRAJ_FIELDS

SHORT = E.SimConfig(duration=1.5, precision="float64")
SHORT32 = SHORT._replace(precision="float32")
SCEN = E.SCENARIOS["s30_050"]._replace(settle=0.5)
SETUP = E.paper()
KEY = jax.random.key(3)


def metrics_dict(m):
    return {k: np.asarray(v) for k, v in m._asdict().items()}


@pytest.mark.parametrize("ctrl", E.CONTROLLERS)
def test_float32_matches_float64(ctrl):
    """Same inputs and noise: every float32 metric within 1 % of float64 over 8 s.

    Clean sensors: a 1 um quantiser turns any rounding difference into a 1 um jump of the
    measurement, so with bench sensors two precisions behave like two noise draws and only
    agree statistically. Scenarios whose errors sit well above float32's floor for y
    (a few nm at 50 mm) are compared.
    """
    cfg = E.SimConfig(duration=8.0)
    prm = SETUP.params._replace(sensors=SENSOR_PRESETS["clean"])
    ids = ["s50_050", "s30_050_load"]
    sc = jax.tree_util.tree_map(lambda *xs: np.array(xs), *(E.SCENARIOS[i] for i in ids))
    keys = jax.random.split(KEY, len(ids))
    r64 = metrics_dict(E.simulate_batch(ctrl, SETUP.gains(ctrl), prm, sc, keys, cfg).metrics)
    r32 = metrics_dict(E.simulate_batch(ctrl, SETUP.gains(ctrl), prm, sc, keys,
                                        cfg._replace(precision="float32")).metrics)
    assert r32["rmse_mm"].dtype == np.float32
    assert not r64["diverged"].any() and not r32["diverged"].any()
    for k in ("mse_mm2", "rmse_mm", "me_mm", "sigma_mm", "ptp_mm", "u_rms", "u_peak"):
        np.testing.assert_allclose(r32[k], r64[k], rtol=0.01, err_msg=k)


def test_plant_open_loop_float32_tracks_float64():
    """The plant alone in float32 stays within 1 um of float64 over 8 s of a sampled sine command."""
    from ehss_jax.model import plant

    def run(dtype):
        prm = E.model.params.cast(SETUP.params, dtype)

        def sample(x, k):
            t = k.astype(dtype) * 1e-3
            us = 0.2 * jnp.sin(2 * jnp.pi * 0.5 * t)
            x = jax.lax.fori_loop(0, 10, lambda j, xs: plant.substep(xs, us, t + j.astype(dtype) * 1e-4, 1e-4,
                                                                     0.0, prm, prm.plant.m), x)
            return x, x[0]

        _, ys = jax.lax.scan(sample, plant.initial_state(prm, dtype), jnp.arange(8000, dtype=jnp.int32))
        return ys

    y64 = np.asarray(jax.jit(lambda: run(jnp.float64))())
    y32 = np.asarray(jax.jit(lambda: run(jnp.float32))()).astype(np.float64)
    assert np.ptp(y64) > 5e-3  # it really moved
    assert np.max(np.abs(y32 - y64)) < 1e-6


def test_float32_program_has_no_float64():
    """A float32 run must not silently promote to float64 anywhere in the loop."""
    closed = jax.make_jaxpr(lambda g, p: E.simulate("wfc", g, p, SCEN, KEY, SHORT32))(SETUP.wfc, SETUP.params)

    def out_dtypes(jaxpr):
        for eqn in jaxpr.eqns:
            for v in eqn.outvars:
                yield str(v.aval.dtype), eqn.primitive.name
            for param in eqn.params.values():
                for j in (param if isinstance(param, (list, tuple)) else (param,)):
                    inner = getattr(j, "jaxpr", None)
                    if inner is not None and hasattr(inner, "eqns"):
                        yield from out_dtypes(inner)
                    elif hasattr(j, "eqns"):
                        yield from out_dtypes(j)

    seen = list(out_dtypes(closed.jaxpr))
    assert len(seen) > 500, "the walk should reach the scan body"
    wide = [(d, p) for d, p in seen if d == "float64"]
    assert not wide, wide[:5]


@pytest.mark.parametrize("ctrl", E.CONTROLLERS)
def test_batch_equals_one_by_one(ctrl):
    n = 4
    masses = np.array([30.0, 40.0, 80.0, 150.0])
    amps = np.array([0.01, 0.03, 0.02, 0.05])
    keys = jax.random.split(KEY, n)
    prm = SETUP.params._replace(plant=SETUP.plant._replace(m=masses))
    sc = SCEN._replace(amp=amps)
    batch = metrics_dict(E.simulate_batch(ctrl, SETUP.gains(ctrl), prm, sc, keys, SHORT).metrics)
    for i in range(n):
        prm_i = SETUP.params._replace(plant=SETUP.plant._replace(m=masses[i]))
        one = metrics_dict(E.simulate_jit(ctrl, SETUP.gains(ctrl), prm_i, SCEN._replace(amp=amps[i]), keys[i],
                                          SHORT).metrics)
        for k, v in one.items():
            np.testing.assert_allclose(batch[k][i], v, rtol=1e-9, atol=1e-12, err_msg=k)


def test_changing_values_does_not_recompile():
    f = jax.jit(lambda g, p, sc, k: E.simulate("pid", g, p, sc, k, SHORT).metrics.rmse_mm)
    f(SETUP.pid, SETUP.params, SCEN, KEY)
    f(SETUP.pid._replace(kp=123.0), SETUP.params._replace(friction=SETUP.friction._replace(sigma0=1e7)),
      SCEN._replace(amp=0.01, mass_factor=2.0), jax.random.key(9))
    assert f._cache_size() == 1


def test_metrics_match_recorded_trajectory():
    """In-scan accumulators against numpy formulas on the recorded trajectory."""
    cfg = SHORT._replace(record_every=1)
    res = E.simulate_jit("bsc", SETUP.bsc, SETUP.params, SCEN, KEY, cfg)
    tr = np.asarray(res.trajectory)
    col = {f: tr[:, i] for i, f in enumerate(TRAJ_FIELDS)}
    sel = col["t"] >= float(SCEN.settle) - 1e-12
    e = (col["x1d"] - col["y"])[sel] * 1e3
    np.testing.assert_allclose(col["e"][sel] * 1e3, e)
    m = metrics_dict(res.metrics)
    np.testing.assert_allclose(m["mse_mm2"], np.mean(e**2), rtol=1e-10)
    np.testing.assert_allclose(m["rmse_mm"], np.sqrt(np.mean(e**2)), rtol=1e-10)
    np.testing.assert_allclose(m["me_mm"], np.max(np.abs(e)), rtol=1e-10)
    np.testing.assert_allclose(m["sigma_mm"], np.std(e), rtol=1e-8)
    np.testing.assert_allclose(m["mean_mm"], np.mean(e), rtol=1e-8)
    np.testing.assert_allclose(m["ptp_mm"], np.ptp(e), rtol=1e-10)
    u = col["u"][sel]
    np.testing.assert_allclose(m["u_rms"], np.sqrt(np.mean(u**2)), rtol=1e-10)
    np.testing.assert_allclose(m["u_peak"], np.max(np.abs(u)), rtol=1e-10)
    # the command's change since the previous sample (the one before the window included; 0 before t = 0)
    du = np.diff(np.concatenate([[0.0], col["u"]]))[sel]
    np.testing.assert_allclose(m["du_rms"], np.sqrt(np.mean(du**2)), rtol=1e-10)
    assert m["du_rms"] > 0
    assert len(tr) == SHORT.n_steps


def test_du_rms_exposes_a_chattering_loop_that_rmse_hides():
    """A fixed BSC design (k1 160 1/s, k2 1.1e4 N s/m, k3 560: the robust design of session 14, set
    here so the check does not follow the shipped gains) at 4x its k1 on the nominal plant (clean
    sensors, float64) limit-cycles inside
    the valve's range: no saturation and an RMSE within 3x the paper design's, while the command's
    sample-to-sample change is orders of magnitude larger (at 3x it is not yet a cycle, at 6x the
    valve saturates). The cycle is checked on the recorded command itself (its high-frequency
    part, u minus a 25 ms moving mean), independently of du_rms."""
    params = SETUP.params._replace(sensors=SENSOR_PRESETS["clean"])
    cfg = SHORT._replace(record_every=1)
    out = {}
    base = SETUP.bsc._replace(k1=160.0, k2=1.1e4, k3=560.0)
    for name, g in (("paper", base), ("fast", base._replace(k1=4.0 * base.k1))):
        res = E.simulate_jit("bsc", g, params, SCEN, KEY, cfg)
        tr = np.asarray(res.trajectory)
        col = {f: tr[:, i] for i, f in enumerate(TRAJ_FIELDS)}
        sel = col["t"] >= float(SCEN.settle) - 1e-12
        u = col["u"]
        hf = (u - np.convolve(u, np.ones(25) / 25, mode="same"))[sel][20:-20]
        out[name] = (metrics_dict(res.metrics), float(np.sqrt(np.mean(hf ** 2))))
    (mp, hp), (mf, hfast) = out["paper"], out["fast"]
    assert not mf["diverged"] and mf["sat_frac"] == 0.0 and mf["u_peak"] < float(SETUP.params.plant.umax)
    assert hfast > 100 * hp and hfast > 1.0  # volts of swing at the sample rate: the fast loop chatters
    assert mf["du_rms"] > 100 * mp["du_rms"]
    assert mf["rmse_mm"] < 3 * mp["rmse_mm"]


def test_welford_stable_in_float32():
    """sigma of a large-offset error in float32 keeps its digits (a sum-of-squares formula would not)."""
    from ehss_jax.model import metrics as met

    rng = np.random.default_rng(0)
    e = (0.05 + 1e-5 * rng.standard_normal(20000)).astype(np.float32)

    def run(es):
        acc = met.init(jnp.float32)
        acc = jax.lax.fori_loop(0, es.shape[0], lambda i, a: met.update(a, es[i], 0.0, 10.0, jnp.bool_(True)), acc)
        return met.finalize(acc, jnp.bool_(False), jnp.nan)

    m = run(jnp.asarray(e))
    np.testing.assert_allclose(float(m.sigma_mm), 1e3 * np.std(e.astype(np.float64)), rtol=2e-2)


def test_noise_is_a_pure_function_of_the_key():
    # BSC reads the (noisy) pressures; bench position noise is pure quantisation.
    a = metrics_dict(E.simulate_jit("bsc", SETUP.bsc, SETUP.params, SCEN, KEY, SHORT).metrics)
    b = metrics_dict(E.simulate_jit("bsc", SETUP.bsc, SETUP.params, SCEN, KEY, SHORT).metrics)
    c = metrics_dict(E.simulate_jit("bsc", SETUP.bsc, SETUP.params, SCEN, jax.random.key(4), SHORT).metrics)
    assert a["rmse_mm"] == b["rmse_mm"]
    assert a["rmse_mm"] != c["rmse_mm"]


def test_clean_sensors_are_ideal():
    """With clean sensors the measured velocity is the true velocity (recorded trajectory)."""
    prm = SETUP.params._replace(sensors=SENSOR_PRESETS["clean"])
    res = E.simulate_jit("pid", SETUP.pid, prm, SCEN, KEY, SHORT._replace(record_every=1))
    tr = np.asarray(res.trajectory)
    np.testing.assert_array_equal(tr[:, TRAJ_FIELDS.index("x2_meas")], tr[:, TRAJ_FIELDS.index("v")])
    # no delay: the applied command is this sample's command (within the saturation). XLA may
    # evaluate the command once per consumer fusion, so the two columns can differ in the last
    # bit; the previous sample's command (a delay) would differ by about 1e-2 relative.
    u = tr[:, TRAJ_FIELDS.index("u")]
    np.testing.assert_allclose(tr[:, TRAJ_FIELDS.index("u_applied")], np.clip(u, -10, 10), rtol=1e-13, atol=0)
    assert np.max(np.abs(np.diff(u))) > 1e-3  # the check above would catch a one-sample shift


def test_divergence_is_flagged_not_fatal():
    """A variation with positive feedback runs into the stroke end: flagged with NaN metrics,
    while its batch neighbour is unaffected."""
    gains = SETUP.pid._replace(kp=np.array([float(SETUP.pid.kp), -1e3]), ki=np.array([float(SETUP.pid.ki), 0.0]),
                               kd=np.array([float(SETUP.pid.kd), 0.0]))
    res = E.simulate_batch("pid", gains, SETUP.params, SCEN, jax.random.split(KEY, 2), SHORT)
    m = metrics_dict(res.metrics)
    assert not m["diverged"][0] and np.isfinite(m["rmse_mm"][0])
    assert m["diverged"][1] and np.isnan(m["rmse_mm"][1]) and np.isfinite(m["t_diverge"][1])
    one = metrics_dict(E.simulate_jit("pid", SETUP.pid, SETUP.params, SCEN, jax.random.split(KEY, 2)[0],
                                      SHORT).metrics)
    np.testing.assert_allclose(m["rmse_mm"][0], one["rmse_mm"], rtol=1e-12)


# --- w/FC internals ---------------------------------------------------------------


def _random_wfc_point(rng, gains):
    model = Model()
    lo, hi = (np.asarray(b) for b in wfc.theta_bounds(gains, model))
    zm = float(dm.z_max(model))
    state = np.concatenate([rng.uniform(lo, hi), rng.uniform(-zm, zm, 2), rng.normal(0, 1e-4, 1)])
    meas = np.array([rng.uniform(-0.05, 0.05), rng.normal(0, 0.05), rng.uniform(2e6, 5e6), rng.uniform(2e6, 5e6)])
    ref = np.array([rng.uniform(-0.05, 0.05), rng.normal(0, 0.1), rng.normal(0, 0.5), rng.normal(0, 2.0)])
    return state, meas, ref


def test_dalpha2c_equals_finite_difference_along_trajectory():
    """dalpha2c (forward mode) against a central difference of alpha2 along the trajectory the
    controller assumes: dx1 = x2, dx2 = dx2^, the estimates moving at their (projected) rates,
    d(int e1) = e1, and the reference moving along its own derivatives."""
    rng = np.random.default_rng(1)
    gains = WFCGains(k1=40.0, k2s1=1500.0, k2s2=800.0, k3s1=60.0, k3s2=20.0, kI=300.0, gamma1=0.5, gamma2=0.1,
                     G1=1e5, G2=10.0, G3=50.0, G4=5.0)
    model = Model()
    dt = 1e-3
    for _ in range(20):
        state, meas, ref = _random_wfc_point(rng, gains)
        terms = wfc.step_terms(jnp.asarray(state), jnp.asarray(meas), jnp.asarray(ref), gains, model, dt)
        x1, x2 = meas[0], meas[1]
        th, z1, z2, ie1 = state[:4], state[4], state[5], state[6]
        rth, rz1, rz2 = (np.asarray(r) for r in terms["rates"])
        e1 = x1 - ref[0]

        def a2_at(eps):
            return float(wfc.alpha2(x1 + eps * x2, x2 + eps * float(terms["dx2_hat"]), th + eps * rth,
                                    z1 + eps * rz1, z2 + eps * rz2, ie1 + eps * e1,
                                    ref[0] + eps * ref[1], ref[1] + eps * ref[2], ref[2] + eps * ref[3],
                                    gains, model)[0])

        eps = 1e-6
        fd = (a2_at(eps) - a2_at(-eps)) / (2 * eps)
        assert np.isclose(float(terms["alpha2"]), a2_at(0.0), rtol=1e-12)
        np.testing.assert_allclose(float(terms["dalpha2c"]), fd, rtol=1e-5, atol=1e-3)


def test_projection_keeps_estimates_in_bounds():
    """For any input, however extreme, theta^ and z^ stay inside their projection bounds."""
    rng = np.random.default_rng(2)
    gains = WFCGains(G1=1e12, G2=1e9, G3=1e9, G4=1e9, gamma1=1e3, gamma2=1e3)
    model = Model()
    lo, hi = (np.asarray(b) for b in wfc.theta_bounds(gains, model))
    zm = float(dm.z_max(model))
    step = jax.jit(jax.vmap(lambda s, m, r: wfc.step(s, m, r, gains, model, 1e-3)[0]))
    n = 4096
    states, meas, refs = zip(*(_random_wfc_point(rng, gains) for _ in range(n)))
    meas = np.array(meas) * rng.choice([1.0, 10.0, 1e3], size=(n, 1))  # far outside normal operation
    new = np.asarray(step(jnp.asarray(np.array(states)), jnp.asarray(meas), jnp.asarray(np.array(refs))))
    assert np.all(np.isfinite(new))
    assert np.all(new[:, :4] >= lo - 1e-9 * np.abs(lo)) and np.all(new[:, :4] <= hi + 1e-9 * np.abs(hi))
    assert np.all(np.abs(new[:, 4:6]) <= zm * (1 + 1e-12))
    assert np.any(new[:, :4] == lo) and np.any(new[:, :4] == hi), "extreme inputs should reach the bounds"


# w/FC only: its law contains BSC's, its tuning specs take reverse mode, and reverse mode
# through the PID loop is exercised by ehss worst's climb (tests/test_worst.py); forward-mode
# gradients of every controller are checked against central differences in tests/test_tune.py.
# Slow (about 17 s, most of it compiling the reverse pass): make test keeps the forward-mode
# gradients of PID and BSC (tests/test_tune.py), make test-slow w/FC's both ways.
@pytest.mark.slow
@pytest.mark.parametrize("ctrl", ["wfc"])
def test_grad_of_rmse_wrt_gains_is_finite(ctrl):
    cfg = E.SimConfig(duration=0.6)
    sc = SCEN._replace(settle=0.2)

    def loss(g):
        return E.simulate(ctrl, g, SETUP.params, sc, KEY, cfg).metrics.rmse_mm

    g = jax.jit(jax.grad(loss))(SETUP.gains(ctrl))
    leaves = jax.tree_util.tree_leaves(g)
    assert all(np.isfinite(np.asarray(x)).all() for x in leaves)
    assert any(np.asarray(x) != 0 for x in leaves), "the loop should depend on the gains"


# --- the compiled-in Stribeck exponent ----------------------------------------------------


def test_specialise_compiles_in_lam_only_when_every_concrete_value_is_two():
    from ehss_jax.simulate import specialise

    fr = SETUP.params.friction
    assert specialise(SHORT, SETUP.params).stribeck_exponent == 2.0
    mixed = SETUP.params._replace(friction=fr._replace(lam=np.array([2.0, 1.5])))
    assert specialise(SHORT, mixed).stribeck_exponent is None
    seen = []
    jax.jit(lambda p: seen.append(specialise(SHORT, p).stribeck_exponent) or 0.0)(SETUP.params)
    assert seen == [None]  # traced values are never assumed


def test_compiled_in_exponent_gives_the_general_curve_and_flags_a_mismatch():
    lam = np.array([2.0, 2.0, 1.5])
    prm = SETUP.params._replace(friction=SETUP.params.friction._replace(lam=lam),
                                plant=SETUP.params.plant._replace(m=np.array([40.0, 80.0, 40.0])))
    keys = jax.random.split(KEY, 3)
    general = metrics_dict(E.simulate_batch("wfc", SETUP.wfc, prm, SCEN, keys, SHORT).metrics)
    fixed = metrics_dict(E.simulate_batch("wfc", SETUP.wfc, prm, SCEN, keys,
                                          SHORT._replace(stribeck_exponent=2.0)).metrics)
    assert not general["diverged"].any()
    # exp(-r**2) against exp(-exp(2 log r)): the same curve up to rounding
    np.testing.assert_allclose(fixed["rmse_mm"][:2], general["rmse_mm"][:2], rtol=1e-6)
    # a row whose lam is not the compiled-in exponent is not silently run with the wrong curve
    assert fixed["diverged"][2] and np.isnan(fixed["rmse_mm"][2]) and not fixed["diverged"][:2].any()


def test_spec_config_compiles_in_lam_only_when_no_row_can_differ():
    from ehss_jax.experiments.spec import parse_spec

    base = 'name = "x"\nduration = 1.0\nsettle = 0.5\nscenarios = ["s30_050"]\n'
    assert parse_spec(base).config().stribeck_exponent == 2.0
    assert parse_spec(base + "[params.friction]\nlam = 1.5\n").config().stribeck_exponent is None
    assert parse_spec(base + "[params.friction]\nlam = { values = [1.5, 2.0] }\n").config().stribeck_exponent is None
    assert parse_spec(base + "[sampling]\nn = 4\n[params.friction]\nlam = { dist = \"uniform\", low = 1.5, high = 2.5 }\n"
                      ).config().stribeck_exponent is None


def test_noiseless_channels_change_no_value_and_flag_a_run_with_that_noise():
    """A channel compiled out draws no normals: zero-noise runs keep their metrics, and a run whose
    scale is not zero there is flagged diverged rather than run without its noise."""
    from ehss_jax.model.params import SENSOR_PRESETS

    s = SENSOR_PRESETS["bench"]
    n = 4
    sens = s._replace(pos_noise=np.array([0.0, 0.0, 0.0, 1e-6]), p_noise=np.array([0.0, 0.0, 0.0, 0.0]))
    load = SETUP.params.load._replace(rand_std=np.array([0.0, 0.0, 0.0, 0.0]), rand_bw=20.0)
    prm = SETUP.params._replace(sensors=sens, load=load,
                                plant=SETUP.params.plant._replace(m=np.array([40.0, 60.0, 80.0, 40.0])))
    keys = jax.random.split(KEY, n)
    for ctrl in ("pid", "wfc"):
        full = metrics_dict(E.simulate_batch(ctrl, SETUP.gains(ctrl), prm, SCEN, keys,
                                             SHORT._replace(precision="float32")).metrics)
        quiet = metrics_dict(E.simulate_batch(ctrl, SETUP.gains(ctrl), prm, SCEN, keys,
                                              SHORT._replace(precision="float32",
                                                             noiseless=("position", "pressure", "load"))).metrics)
        assert not full["diverged"].any()
        # the zero-noise rows: the same values (a zero scale times a normal is zero either way)
        np.testing.assert_allclose(quiet["rmse_mm"][:3], full["rmse_mm"][:3], rtol=1e-6, atol=0)
        # the row with position noise is not silently simulated without it
        assert quiet["diverged"][3] and np.isnan(quiet["rmse_mm"][3]) and not quiet["diverged"][:3].any()
    with pytest.raises(ValueError, match="noiseless: unknown channel"):
        E.simulate_batch("pid", SETUP.pid, prm, SCEN, keys, SHORT._replace(noiseless=("velocity",)))


def test_spec_noiseless_follows_the_spec_structure():
    from ehss_jax.experiments.spec import parse_spec

    base = 'name = "x"\nduration = 1.0\nsettle = 0.5\nscenarios = ["s30_050"]\n'
    # bench sensors: no position noise (a quantiser only) and no random load, pressure noise on
    assert parse_spec(base).noiseless == ("position", "load")
    assert parse_spec(base + 'sensors = "clean"\n').noiseless == ("position", "pressure", "load")
    assert parse_spec(base + "[params.sensors]\npos_noise = 1e-6\n").noiseless == ("load",)
    varied = parse_spec(base + "[sampling]\nn = 4\n[params.load]\nrand_std = { dist = \"uniform\", low = 0.0, high = 10.0 }\n")
    assert varied.noiseless == ("position",)
    assert varied.sweep_config().noiseless == ("position",) and varied.config().noiseless == ()
