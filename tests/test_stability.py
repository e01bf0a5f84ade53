"""Frozen-time linear stability (ehss_jax.stability) against independent references: numpy's
eigensolver, the simulated loop's own growth, the momentum and orifice equations written here,
and the stability-informed tuning gradient against its definition."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ehss_jax import stability as stab
from ehss_jax.model import plant as plant_mod
from ehss_jax.model.params import SENSOR_PRESETS, PIDGains, Setup, SimConfig
from ehss_jax.simulate import TRAJ_FIELDS, simulate_jit


def numpy_log_radius(J):
    J = np.asarray(J, dtype=float)
    frozen = np.all(J == np.eye(len(J)), axis=1)
    J = np.where(frozen[:, None] | frozen[None, :], 0.0, J)
    return np.log(np.max(np.abs(np.linalg.eigvals(J))))


def test_log_spectral_radius_matches_numpy_eig():
    rng = np.random.default_rng(0)
    mats = []
    for n in (3, 6, 10):
        A = rng.normal(size=(n, n)) / np.sqrt(n)
        D = np.diag(10.0 ** rng.uniform(-6, 6, n))  # badly scaled, as loop states are (m, Pa, V)
        mats.append(D @ A @ np.linalg.inv(D))
    R = np.array([[0.0, -1.0], [1.0, 0.0]]) * 0.999  # a complex dominant pair
    mats.append(np.block([[R, np.ones((2, 2))], [np.zeros((2, 2)), 0.5 * np.eye(2)]]))
    mats.append(np.array([[0.9, 1.0, 0.0], [0.0, 0.9, 1.0], [0.0, 0.0, 0.9]]))  # a Jordan block (defective)
    F = np.array([[0.5, 2.0, 0.0], [0.0, 1.0, 0.0], [0.3, 0.1, 0.2]])  # row 1 frozen: eigenvalue 1 removed
    mats.append(F)
    for J in mats:
        got = float(stab.log_spectral_radius(jnp.asarray(J)))
        assert got == pytest.approx(numpy_log_radius(J), abs=5e-4)
    assert numpy_log_radius(F) == pytest.approx(np.log(0.5))


def test_log_spectral_radius_derivative():
    """Matches central differences at a simple dominant eigenvalue, and stays finite at a
    repeated one (where an eigensolver's derivative is NaN)."""
    rng = np.random.default_rng(1)
    A = jnp.asarray(rng.normal(size=(5, 5)))
    dA = jnp.asarray(rng.normal(size=(5, 5)))
    f = lambda s: stab.log_spectral_radius(A + s * dA)
    d = float(jax.grad(f)(0.0))
    eps = 1e-6
    fd = (numpy_log_radius(A + eps * dA) - numpy_log_radius(A - eps * dA)) / (2 * eps)
    assert d == pytest.approx(fd, rel=1e-3, abs=1e-6)
    # a complex dominant pair in a badly scaled matrix (the left and right eigenvectors must be
    # paired to the same eigenvalue, and conjugated correctly, for this to match)
    R = np.array([[0.6, -0.7], [0.7, 0.6]])
    C = np.block([[R, rng.normal(size=(2, 3))], [np.zeros((3, 2)), np.diag([0.5, -0.4, 0.2])]])
    D = np.diag(10.0 ** rng.uniform(-5, 5, 5))
    C = jnp.asarray(D @ C @ np.linalg.inv(D))
    lam = np.linalg.eigvals(np.asarray(C))
    assert np.iscomplex(lam[np.argmax(np.abs(lam))])
    dC = jnp.asarray(D @ rng.normal(size=(5, 5)) @ np.linalg.inv(D))
    d = float(jax.grad(lambda s: stab.log_spectral_radius(C + s * dC))(0.0))
    fd = (numpy_log_radius(C + eps * dC) - numpy_log_radius(C - eps * dC)) / (2 * eps)
    assert d == pytest.approx(fd, rel=1e-4, abs=1e-7)
    twin = jnp.diag(jnp.array([0.8, 0.8, 0.3]))
    g = jax.grad(lambda M: stab.log_spectral_radius(M))(twin)
    assert np.all(np.isfinite(np.asarray(g)))


def test_wfc_growth_derivative_matches_central_differences():
    """The growth's derivative in w/FC's gains (reverse mode, as its tuning takes it) is that of
    its value, by central differences of the values: through the controller's estimates and
    integrator, the balancing and the frozen-state removal."""
    from ehss_jax.experiments.gains import read_gains_file

    st = Setup()
    cfg = SimConfig(duration=0.5, substeps=3)
    names = ("k1", "k2s1", "kI", "gamma1", "G1", "G3")
    # the shipped robust design with k1 ten times too high: a loop that grows (about 150/s),
    # where the tuner uses this derivative (at the design itself the dominant mode is neutral)
    base = st.gains("wfc")._replace(**read_gains_file("robust")["wfc"])
    base = base._replace(k1=10.0 * base.k1)
    phi = jnp.log(jnp.array([getattr(base, n) for n in names]))

    # the operating points are held (growth_rates' contract), so the differences hold them too
    X, k = stab.operating_points("wfc", base, st.params, st.scenario, st.model, cfg, n_points=4)

    def growth(p):
        g = base._replace(**{n: jnp.exp(p[i]) for i, n in enumerate(names)})
        return stab.growth_rates("wfc", g, st.params, st.scenario, st.model, cfg, X, k)

    rates = jax.jit(growth)
    jac = np.asarray(jax.jit(jax.jacrev(growth))(phi))  # (points, gains)
    eps = 1e-5
    fd = np.stack([(np.asarray(rates(phi + eps * e)) - np.asarray(rates(phi - eps * e))) / (2 * eps)
                   for e in np.eye(len(names))], axis=1)
    assert np.all(np.asarray(rates(phi)) > 50.0)
    assert np.all(np.isfinite(jac)) and np.abs(fd).max() > 1.0  # the rates do move with these gains
    np.testing.assert_allclose(jac, fd, rtol=2e-4, atol=1e-4 * np.abs(fd).max())


def test_tracking_state_balances_the_momentum_and_the_orifices():
    """The operating point carries the reference's force and passes the piston's flow,
    by MODEL.md section 1 written out here."""
    st = Setup()
    p, fr = st.plant, st.friction
    for t in (0.1, 0.7, 1.3, 2.9):
        w = 2 * np.pi * 0.5
        ref = jnp.array([0.03 * np.sin(w * t), 0.03 * w * np.cos(w * t), -0.03 * w * w * np.sin(w * t), 0.0])
        x = np.asarray(plant_mod.tracking_state(ref, t, st.params, p.m))
        y, v, P1, P2, z, xv = x
        g = fr.Fc + (fr.Fs - fr.Fc) * np.exp(-(abs(v) / fr.vs) ** fr.lam)
        assert z == pytest.approx(np.sign(v) * g / fr.sigma0, rel=1e-9)
        Ff = g * np.sign(v) + fr.sigma2 * v  # dz = 0 at the steady state
        assert p.A1 * P1 - p.A2 * P2 == pytest.approx(p.m * float(ref[2]) + p.B * v + Ff, rel=1e-9, abs=1e-6)
        R1 = np.sqrt(p.Ps - P1) if v >= 0 else np.sqrt(P1 - p.Pr)
        R2 = np.sqrt(P2 - p.Pr) if v >= 0 else np.sqrt(p.Ps - P2)
        assert p.kq * xv * R1 == pytest.approx(p.A1 * v + p.Ct * (P1 - P2), rel=1e-9)
        assert R1 / R2 == pytest.approx(p.A1 / p.A2, rel=1e-9)  # the two orifices pass equal piston flows
        assert (y, v) == pytest.approx((float(ref[0]), float(ref[1])))


def _simulated_growth(kp, ki, cfg, st, sc, y0s=(1e-8, 2e-8)):
    """Growth rate of the difference of two simulated runs that differ only in a tiny initial
    offset: the loop's linear dynamics, with any steady offset cancelled."""
    ys = []
    for y0 in y0s:
        params = st.params._replace(sensors=SENSOR_PRESETS["clean"], plant=st.plant._replace(y0=y0))
        res = simulate_jit("pid", PIDGains(kp=kp, ki=ki, kd=0.0, tf=0.002), params, sc, jax.random.key(0), cfg, st.model)
        ys.append(np.asarray(res.trajectory)[:, TRAJ_FIELDS.index("y")])
    env = np.abs(ys[1] - ys[0]).reshape(-1, 25).max(axis=1)  # 25 ms envelopes
    t = (np.arange(len(env)) + 0.5) * 0.025
    keep = (t > 0.05) & (env < 1e-5) & (env > 1e-16)  # linear regime, above round-off
    return np.polyfit(t[keep], np.log(env[keep]), 1)[0], params


# jitted with the gains and plant as arguments: the three cases below share one program each
_loop_growth = jax.jit(stab.loop_growth, static_argnames=("controller", "config", "n_points"))


@pytest.mark.parametrize("kp, ki, unstable", [(2000.0, 0.0, True), (3000.0, 0.0, True), (1000.0, 3e4, False)])
def test_growth_rate_predicts_the_simulated_loop(kp, ki, unstable):
    """PID holding a set point on the nominal plant, clean sensors, float64: the predicted
    growth rate is the rate at which a small perturbation of the simulated loop grows
    (within 15 %), and a loop that decays is predicted stable."""
    st = Setup()
    sc = st.scenario._replace(amp=0.0, settle=0.0)
    cfg = SimConfig(duration=0.6, substeps=4, record_every=1)
    measured, params = _simulated_growth(kp, ki, cfg, st, sc)
    predicted = float(_loop_growth("pid", PIDGains(kp=kp, ki=ki, kd=0.0, tf=0.002), params, sc, st.model, cfg))
    if unstable:
        assert measured > 3.0 and predicted == pytest.approx(measured, rel=0.15)
    else:
        assert measured < -10.0
        assert predicted < 1.0 / cfg.duration  # at most the neutral mode of LuGre's memory at rest


@pytest.fixture(scope="module")
def informed():
    """A PID batch of four plants at gains where the heavy plants' loops grow, with the
    per-run Jacobians of the loss's terms, plain and stability-informed (one program)."""
    from ehss_jax.experiments.spec import parse_spec
    from ehss_jax.experiments.tune import make_batch, make_runs, tune_config

    text = """
name = "t_stab"
seed = 3
precision = "float64"
duration = 0.6
settle = 0.2
substeps = 4
sensors = "clean"
controllers = ["pid"]
scenarios = ["s30_050"]
[sampling]
n = 4
[params.plant]
m = { dist = "loguniform", low = 20.0, high = 300.0 }
[tune]
gains = ["kp", "ki", "kd"]
loss = "rmse"
max_evals = 10
"""
    spec = parse_spec(text)
    cfg = tune_config(spec)
    batch = make_batch(spec, spec.seed, spec.n_samples)
    runs = make_runs(spec, cfg, spec.config())
    phi = jnp.log(jnp.array([1500.0, 3e4, 2.0]))

    @jax.jit  # both in one program: compiled once
    def jacobians(p):
        def f(p, stability):
            terms, aux = runs(p, batch, None, stability)
            return terms, (terms, aux["loss"])
        return jax.jacfwd(f, has_aux=True)(p, False), jax.jacfwd(f, has_aux=True)(p, True)

    (J_plain, (plain, loss_p)), (J_inf, (informed, loss_s)) = jax.tree_util.tree_map(np.asarray, jacobians(phi))
    return spec, cfg, batch, phi, J_plain, plain, loss_p, J_inf, informed, loss_s


@pytest.mark.slow  # its fixture's jacfwd pair and the reverse-mode growth derivative: about 80 s
def test_stability_informed_gradient(informed):
    """The loss value is the plain one; a stable run keeps its pathwise derivative, an
    unstable one is credited with its own size along its stabilising direction (the
    definition in tune._stabilising, computed here from loop_growth by central differences)."""
    spec, cfg, batch, phi, J_plain, plain, loss_p, J_inf, informed, loss_s = informed
    np.testing.assert_array_equal(plain, informed)
    assert float(loss_p) == float(loss_s)

    setup = batch[0]
    config = spec.config()

    n = len(batch[1])

    def growth_of(p, row):
        g = PIDGains(kp=jnp.exp(p[0]), ki=jnp.exp(p[1]), kd=jnp.exp(p[2]), tf=0.002)
        return stab.loop_growth("pid", g, row.params, row.scenario, row.model, config)

    # every run at phi and at phi +- eps along each gain, in one call (7 x n single-run growths)
    eps = 1e-4
    points = np.concatenate([np.asarray(phi)[None], np.asarray(phi) + eps * np.eye(3), np.asarray(phi) - eps * np.eye(3)])
    axes = jax.tree_util.tree_map(lambda a: 0 if np.ndim(a) else None, setup)  # per-run fields, shared ones
    each = jax.jit(jax.vmap(jax.vmap(growth_of, in_axes=(0, None)), in_axes=(None, axes)))
    G = np.asarray(each(jnp.asarray(points), setup))  # (n, 7)

    n_unstable = 0
    for i in range(n):
        g0 = G[i, 0]
        if g0 <= 1.0 / spec.duration:
            np.testing.assert_allclose(J_inf[:, i], J_plain[:, i], rtol=1e-12)
            continue
        n_unstable += 1
        dg = (G[i, 1:4] - G[i, 4:7]) / (2 * eps)
        unit = dg / np.linalg.norm(dg)
        for term in range(2):  # the RMSE and the overdrive
            np.testing.assert_allclose(J_inf[term, i], plain[term, i] * unit, rtol=2e-3,
                                       atol=1e-9)
    assert 1 <= n_unstable < len(batch[1])  # at these gains the heavy plants' loops grow, the light ones' do not
    # reverse mode (w/FC's specs) takes each run's direction by one reverse pass per run: the same
    # directions as forward mode's, which the informed Jacobian above carries (an unstable run's
    # RMSE derivative over its RMSE). All of the mode's own code is in _stabilising, so it is
    # compared there alone (unit terms: an unstable run's derivative is its direction, a stable run's zero).
    import dataclasses

    from ehss_jax.experiments.tune import _stabilising

    ones = jnp.ones(len(batch[1]))
    rev = dataclasses.replace(cfg, mode="reverse")
    d_rev = np.asarray(jax.jit(jax.jacfwd(lambda p: _stabilising(p, rev, setup, config, (ones, ones))[0]))(phi))
    grows = G[:, 0] > 1.0 / spec.duration
    d_fwd = np.where(grows[:, None], J_inf[0] / plain[0][:, None], 0.0)
    assert np.count_nonzero(np.linalg.norm(d_rev, axis=1) > 0.99) == n_unstable
    np.testing.assert_allclose(d_rev, d_fwd, rtol=1e-7, atol=1e-12)
    # tune.unstable_efolds raises the bar: a run is unstable where growth x duration exceeds it.
    # Set between the flagged runs' growths, it must flag exactly those above it (from G, here).
    efolds = G[grows, 0] * spec.duration
    bar = float(np.median(efolds))
    high = dataclasses.replace(cfg, unstable_efolds=bar)
    d_bar = np.asarray(jax.jit(jax.jacfwd(lambda p: _stabilising(p, high, setup, config, (ones, ones))[0]))(phi))
    above = G[:, 0] * spec.duration > bar
    assert 1 <= above.sum() < grows.sum()  # the bar splits the flagged runs
    np.testing.assert_array_equal(np.linalg.norm(d_bar, axis=1) > 0.99, above)
    np.testing.assert_allclose(d_bar[above], d_fwd[above], rtol=1e-7, atol=1e-12)
    np.testing.assert_array_equal(d_bar[~above], 0.0)


@pytest.mark.slow  # shares the informed fixture (about 30 s more)
def test_the_cvar_gradient_from_its_tail_runs_is_the_whole_batch_gradient(informed):
    """A CVaR's gradient taken from a sub-batch holding only the runs with a derivative
    (tail_gradient: the tail and the overdriven ones, the rest padding) equals the whole
    batch's, assembled here from the per-run Jacobians: the mean of the tail runs' RMSE
    derivatives plus the overdrive penalty's, stability-informed."""
    import dataclasses

    from ehss_jax.experiments.tune import (_gather, make_direction, make_loss, no_direction, plan_chunks, plan_rows,
                                           tail_gradient)

    spec, cfg, batch, phi, J_plain, plain, _, J_inf, terms, _ = informed
    cfg = dataclasses.replace(cfg, loss="cvar", alpha=0.5, saturation_weight=1.0)
    n = len(batch[1])
    config = spec.config()
    m, fg = tail_gradient(spec, cfg, config, n)
    _, aux = jax.jit(make_loss(spec, cfg, config))(phi, batch)
    needed, tail = np.asarray(aux["rows"]["needed"]), np.asarray(aux["rows"]["tail"])
    k = int(np.ceil(0.5 * n))
    worst = np.argsort(-terms[0])[:k]
    assert set(np.flatnonzero(tail)) == set(worst)  # the tail: the k largest RMSEs
    assert set(np.flatnonzero(needed)) == set(worst) | set(np.flatnonzero(terms[1] > 0))
    idx = plan_rows(needed, m)
    assert idx is not None and len(idx) == m < n and set(np.flatnonzero(needed)) <= set(idx)
    g = np.asarray(jax.jit(fg)(phi, _gather(batch, idx), jnp.asarray(tail[idx]), jnp.int32(spec.n_steps)))
    ref = J_inf[0][worst].sum(axis=0) / k + (2 * terms[1][:, None] * J_inf[1]).sum(axis=0) / n
    np.testing.assert_allclose(g, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    assert plan_rows(np.ones(n, bool), m) is None  # needed runs that do not fit in one sub-batch
    # the stability analysis as a program of its own, its direction passed in: the same gradient
    direction = jax.jit(make_direction(spec, cfg, config))(phi, _gather(batch, idx))
    g_dir = np.asarray(jax.jit(fg)(phi, _gather(batch, idx), jnp.asarray(tail[idx]), jnp.int32(spec.n_steps),
                                   None, direction))
    np.testing.assert_allclose(g_dir, g, rtol=1e-12, atol=1e-14 * np.abs(ref).max())
    # every run treated as needed: its gradient summed over sub-batches (plan_chunks), each run
    # kept in one of them, is still the whole batch's (a run outside the tail adds nothing)
    chunks = plan_chunks(np.ones(n, bool), m)
    assert len(chunks) == 2
    g_sum = sum(np.asarray(jax.jit(fg)(phi, _gather(batch, i), jnp.asarray(tail[i]), jnp.int32(spec.n_steps),
                                       jnp.asarray(keep))) for i, keep in chunks)
    np.testing.assert_allclose(g_sum, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    # and the pathwise field through the same program: no run marked unstable gives the plain Jacobians'
    plain_ref = J_plain[0][worst].sum(axis=0) / k + (2 * plain[1][:, None] * J_plain[1]).sum(axis=0) / n
    g_plain = np.asarray(jax.jit(fg)(phi, _gather(batch, idx), jnp.asarray(tail[idx]), jnp.int32(spec.n_steps),
                                     None, no_direction(m, len(phi), phi.dtype)))
    np.testing.assert_allclose(g_plain, plain_ref, rtol=1e-9, atol=1e-12 * np.abs(plain_ref).max())
    assert not np.allclose(plain_ref, ref, rtol=1e-3)  # the two fields differ here (the heavy plants grow)
