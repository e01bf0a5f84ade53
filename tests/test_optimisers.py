"""The tuning methods on analytic problems (no simulation): the budget's accounting, the
line search's rules, and that each method finds a known minimum."""

import math

import numpy as np
import pytest

from ehss_jax.experiments import optimisers as opt


def quadratic(centre, weights):
    """f = sum w_i (x_i - c_i)^2, its exact gradient whatever the window (the window only
    matters to a simulated loop), and a call counter."""
    c, w = np.asarray(centre, float), np.asarray(weights, float)
    calls = {"f": 0, "fg": 0}

    def f(x):
        calls["f"] += 1
        return float(np.sum(w * (x - c) ** 2))

    def fg(x, window):
        calls["fg"] += 1
        return float(np.sum(w * (x - c) ** 2)), 2 * w * (x - c)

    return f, fg, calls


def problem(f, fg, k, **kw):
    kw.setdefault("max_evals", 400)
    return opt.Problem(f=f, fg=fg, lo=np.full(k, -10.0), hi=np.full(k, 10.0), phi0=np.zeros(k),
                       grad_cost=kw.pop("grad_cost", 5.0), runs=7, **kw)


SETTINGS = {"horizon_samples": 100, "window0_samples": 100}  # one window: the whole horizon


def test_the_budget_counts_a_gradient_at_its_price_and_stops_the_method():
    f, fg, calls = quadratic([1.0, -2.0, 0.5], [1.0, 10.0, 0.1])
    p = problem(f, fg, 3, max_evals=23, grad_cost=5.0)
    why = opt.run("gradient", p, 0, SETTINGS)
    assert why == "budget spent"
    assert p.evals == calls["f"] + 5.0 * calls["fg"] <= 23
    assert p.n_forward == calls["f"] and p.n_gradient == calls["fg"]
    assert p.history[-1]["closed_loops"] == p.evals * 7
    # the incumbent is the best value the method was shown
    assert p.best_f == min(h["train_loss"] for h in p.history)


def test_gradient_method_reaches_the_minimum_of_a_badly_scaled_quadratic():
    centre = [1.0, -2.0, 0.5, 3.0]
    f, fg, _ = quadratic(centre, [100.0, 1.0, 0.01, 3.0])  # curvatures over four decades
    p = problem(f, fg, 4)
    opt.run("gradient", p, 0, SETTINGS)
    assert p.best_f < 1e-8
    np.testing.assert_allclose(p.best_phi, centre, atol=2e-3)


@pytest.mark.parametrize("method", ["nelder-mead", "cmaes"])
def test_derivative_free_methods_reach_the_minimum(method):
    centre = [1.0, -2.0, 0.5]
    f, fg, calls = quadratic(centre, [10.0, 1.0, 0.1])
    p = problem(f, fg, 3, max_evals=600)
    assert opt.run(method, p, 0, SETTINGS) == "budget spent"
    assert calls["fg"] == 0  # derivative-free: never a gradient
    assert p.best_f < 1e-5
    np.testing.assert_allclose(p.best_phi, centre, atol=2e-2)


def test_ray_tries_longer_then_shorter_steps_within_its_limits():
    ts = list(opt._ray(0.5, 0.02, 2.0))
    assert ts[:3] == [1.0, 2.0, 4.0]  # 4 x 0.5 = 2 log units, the cap
    assert all(t * 0.5 >= 0.02 for t in ts)
    assert all(b < a for a, b in zip(ts[3:], ts[4:]))
    assert list(opt._ray(1.5, 0.02, 2.0))[:2] == [1.0, 0.3]  # 2 x 1.5 exceeds the cap


@pytest.mark.parametrize("centre, tried, second_gradient_at", [(3.0, [0.5, 1.0, 2.0], 2.0),
                                                              (1.2, [0.5, 1.0, 2.0], 1.0)])
def test_expand_doubles_a_lowering_step_while_the_loss_keeps_falling(centre, tried, second_gradient_at):
    """f = (x - c)^2 from 0, whose first step is the normalised gradient times 0.5: x = 0.5
    lowers the loss. With ``expand`` the step doubles while each doubling lowers it more, up to
    the 2-log-unit cap: for c = 3 to 2.0; for c = 1.2 it stops at 1.0, since 2.0 is worse
    (f = 0.49, 0.04, 0.64). Without it the method takes 0.5 and asks for the next gradient."""
    f, fg, _ = quadratic([centre], [1.0])
    xs, gs = [], []

    def f_seen(x):
        xs.append(float(x[0]))
        return f(x)

    def fg_seen(x, window):
        gs.append(float(x[0]))
        return fg(x, window)

    on = problem(f_seen, fg_seen, 1, max_evals=30)
    opt.run("gradient", on, 0, {**SETTINGS, "expand": True})
    assert xs[:4] == pytest.approx([0.0] + tried) and gs[:2] == pytest.approx([0.0, second_gradient_at])
    xs.clear()
    gs.clear()
    off = problem(f_seen, fg_seen, 1, max_evals=30)
    opt.run("gradient", off, 0, SETTINGS)  # expand off: the default
    assert xs[:2] == pytest.approx([0.0, 0.5]) and gs[:2] == pytest.approx([0.0, 0.5])


def test_a_gradient_at_a_point_and_window_already_seen_is_reused():
    # the minimum lies on the box's bound: the method's last cycle returns to its point, where
    # every field is one it has computed already
    f, fg, calls = quadratic([20.0, 0.0], [1.0, 1.0])
    p = problem(f, fg, 2, max_evals=300)
    assert opt.run("gradient", p, 0, {"horizon_samples": 100, "window0_samples": 20}) == "converged"
    keys = [(tuple(h["phi"]), h["window"]) for h in p.history if h["kind"] == "gradient"]
    assert len(keys) == len(set(keys)) == calls["fg"]


def test_a_point_evaluated_lately_is_neither_recomputed_nor_charged():
    f, fg, calls = quadratic([1.0], [1.0])
    p = problem(f, fg, 1)
    p.start()
    assert p.value(np.array([0.25])) == p.value(np.array([0.25]))
    assert calls["f"] == 1 and p.evals == 1.0


def test_a_box_pinned_start_does_not_loop():
    # the minimum lies outside the box: the method must stop on the bound, not spin
    f, fg, _ = quadratic([20.0, 0.0], [1.0, 1.0])
    p = problem(f, fg, 2, max_evals=300)
    opt.run("gradient", p, 0, SETTINGS)
    np.testing.assert_allclose(p.best_phi, [10.0, 0.0], atol=1e-3)


def test_a_biased_steep_derivative_does_not_stop_the_flat_gains_from_moving():
    """A windowed field can overstate a steep gain's derivative at the floor of its valley, as
    on tune_wfc (benchmarks/RESULTS.md): here gain 0 sits at its minimum, its reported
    derivative is 5, and the other nine fall along a gentle slope (derivative -0.01 each).
    Along the quasi-Newton direction only steps too short to matter lower the true loss; the
    gradient's sign, one step for every gain alike, lowers it by 0.004. Without the fallback
    (sign_step 0) the method stops next to the start."""
    k = 10

    def f(x):
        return float(0.5 * x[0] ** 2 - 0.01 * np.sum(x[1:]))

    def fg(x, window):
        g = np.concatenate([[5.0 + x[0]], np.full(k - 1, -0.01)])  # gain 0's derivative biased by +5
        return f(x), g

    on = problem(f, fg, k, max_evals=300)
    opt.run("gradient", on, 0, {**SETTINGS, "sign_step": 0.1})
    off = problem(f, fg, k, max_evals=300)
    opt.run("gradient", off, 0, {**SETTINGS, "sign_step": 0.0})
    assert off.best_f > -1e-6  # along -H g only steps too small to matter helped
    # one sign step of 0.1 per gain: 9 x 0.001 gained on the slope, 0.005 lost on gain 0's valley wall
    assert on.best_f == pytest.approx(-0.004, abs=2e-4)
    assert np.all(on.best_phi[1:] >= 0.1 - 1e-12) and -0.11 < on.best_phi[0] < 0


def test_where_the_first_field_misleads_the_second_takes_over():
    """Two gradient fields of one loss (tune: stability-informed, then plain pathwise). Here
    the first is the true gradient while the loss is above 1 and points uphill below it, as
    a stabilising direction does once the loop it stabilises no longer sets the error. Where
    neither of its steps lowers the loss the method tries the second field, which is right
    everywhere, and keeps it; without the second field it stops below 1, far from the
    minimum. A gradient of the second field costs its own price."""
    c, w = np.array([2.0, -1.0]), np.array([1.0, 4.0])
    calls = {"f": 0, "fg": 0, "alt": 0}

    def f(x):
        calls["f"] += 1
        return float(np.sum(w * (x - c) ** 2))

    def value(x):
        return float(np.sum(w * (x - c) ** 2))

    def fg(x, window):
        calls["fg"] += 1
        g = 2 * w * (x - c)
        return value(x), (g if value(x) > 1.0 else -g)

    def fg_alt(x, window):
        calls["alt"] += 1
        return value(x), 2 * w * (x - c)

    on = problem(f, fg, 2, fg_alt=fg_alt, grad_cost_alt=4.0)
    opt.run("gradient", on, 0, SETTINGS)
    assert on.best_f < 1e-8
    np.testing.assert_allclose(on.best_phi, c, atol=1e-4)
    assert on.n_gradient_alt == calls["alt"] > 0 and on.n_gradient == calls["fg"] + calls["alt"]
    assert on.evals == calls["f"] + 5.0 * calls["fg"] + 4.0 * calls["alt"]
    # it stays with the field that gives steps: the first field is asked again only where the
    # second one's steps fail too (at the minimum), not at every step
    assert calls["fg"] <= 2 + sum(h["train_loss"] > 1.0 for h in on.history if h["kind"] == "gradient")

    off = problem(value, fg, 2)
    opt.run("gradient", off, 0, SETTINGS)
    assert 1e-3 < off.best_f <= 1.0
    with pytest.raises(ValueError, match="no second gradient field"):
        off.value_and_grad(np.zeros(2), alt=True)


def test_after_a_sign_step_rescues_a_field_the_other_field_is_asked():
    """The first field reports a steep derivative on gain 0, which sits at its minimum, and a
    tiny one on gain 1, as the stability-informed field did on tune_pid seed 12
    (benchmarks/RESULTS.md, session 12). Its quasi-Newton step fails at every length. Its
    sign step lowers the loss, but only once backtracked to a tenth of its length. When such
    a crumb counted as the field's step, the method kept the field for 95 of 100 evaluations
    and ended at 0.48. A field whose quasi-Newton step failed is suspect, so after a sign
    step the other field (the true gradient here) is asked from a fresh start. The method then
    reaches the minimum, 0 at x = (0, 1)."""
    def f(x):
        return float(50 * x[0] ** 2 + 0.5 * (x[1] - 1) ** 2)

    def fg(x, window):
        return f(x), np.array([1.0, -0.001])

    def fg_alt(x, window):
        return f(x), np.array([100 * x[0], x[1] - 1])

    runs = {}
    for on in (False, True):
        p = problem(f, fg, 2, fg_alt=fg_alt, grad_cost_alt=4.0, max_evals=100)
        settings = SETTINGS if on else {**SETTINGS, "switch_after_sign": False}
        runs[on] = (opt.run("gradient", p, 0, settings), p)
    why, on = runs[True]
    assert why == "converged" and on.best_f < 1e-10
    np.testing.assert_allclose(on.best_phi, [0.0, 1.0], atol=1e-5)
    first_alt = next(h["evaluations"] for h in on.history if h["kind"] == "gradient_alt")
    assert first_alt < 30
    _, off = runs[False]
    assert off.best_f > 0.4 and off.n_gradient_alt <= 1


def test_batched_trials_take_the_sequential_path_and_charge_every_trial():
    """tune.batch_trials: the line search's 1x, 2x and 4x trials in one batched pass. On a
    deterministic loss the method visits the same points as without it (the batched values
    are the loss's own), every point is charged once, and the batched calls are counted."""
    centre, weights = [1.0, -2.0, 0.5], [1.0, 10.0, 0.1]
    f, fg, calls = quadratic(centre, weights)
    seq = problem(f, fg, 3, max_evals=2000)
    why_seq = opt.run("gradient", seq, 0, {**SETTINGS, "expand": True})

    f2, fg2, calls2 = quadratic(centre, weights)
    batches = []

    def f_many(phis):
        assert len(phis) == opt.TRIALS
        batches.append(len(phis))
        return [float(np.sum(np.asarray(weights) * (x - np.asarray(centre)) ** 2)) for x in phis]

    bat = problem(f2, fg2, 3, max_evals=2000, f_many=f_many)
    why_bat = opt.run("gradient", bat, 0, {**SETTINGS, "expand": True})
    assert batches, "no batched pass was made"
    # every point the sequential run visited, the batched run visited too, in the same order
    seen_seq = [h["phi"].tobytes() for h in seq.history]
    seen_bat = [h["phi"].tobytes() for h in bat.history]
    it = iter(seen_bat)
    assert all(any(k == b for b in it) for k in seen_seq), "the sequential path is not a subsequence"
    # each visited point charged exactly once, a gradient at its price
    assert bat.evals == pytest.approx(bat.n_forward + 5.0 * bat.n_gradient)
    assert bat.n_forward == len([h for h in bat.history if h["kind"] == "forward"])
    assert len(set(k for k, h in zip(seen_bat, bat.history) if h["kind"] == "forward")) == bat.n_forward
    # the batched passes replaced single calls: fewer of them, more points evaluated in all
    assert calls2["f"] + len(batches) < calls["f"] and bat.n_forward >= seq.n_forward
    assert why_seq == why_bat == "converged"
    np.testing.assert_array_equal(bat.best_phi, seq.best_phi)


def test_cmaes_population_in_batched_passes_takes_the_same_path():
    """tune.batch_trials for CMA-ES: each population in passes of TRIALS points. On a
    deterministic loss the search is the same as point by point (same seed), every point
    charged once."""
    centre, weights = [1.0, -2.0, 0.5], [1.0, 10.0, 0.1]
    f, fg, calls = quadratic(centre, weights)
    seq = problem(f, fg, 3, max_evals=120)
    opt.run("cmaes", seq, 5, {})
    f2, fg2, calls2 = quadratic(centre, weights)
    passes = []

    def f_many(phis):
        passes.append(len(phis))
        return [float(np.sum(np.asarray(weights) * (x - np.asarray(centre)) ** 2)) for x in phis]

    bat = problem(f2, fg2, 3, max_evals=120, f_many=f_many)
    opt.run("cmaes", bat, 5, {})
    assert passes and set(passes) == {opt.TRIALS} and bat.n_batched == len(passes)
    assert calls2["f"] < calls["f"]  # most points came from the batched passes
    assert [h["phi"].tobytes() for h in bat.history] == [h["phi"].tobytes() for h in seq.history]
    assert bat.evals == seq.evals == bat.n_forward
    np.testing.assert_array_equal(bat.best_phi, seq.best_phi)


@pytest.fixture
def no_hang():
    """A failing run here is an endless loop: end it after 60 s instead of hanging the suite."""
    import signal

    def fail(*_):
        raise TimeoutError("the method did not stop")

    old = signal.signal(signal.SIGALRM, fail)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def test_nelder_mead_on_a_flat_loss_spends_its_budget_instead_of_repeating_itself(no_hang):
    # A flat loss (every run diverged: the penalty everywhere) never improves the incumbent, so
    # each restart began where the last one did; the deterministic simplex then retraced the same
    # points, all still cached, none charged, and the run never ended (robust_bsc seed 12,
    # session 35). A restart that follows no improvement now turns its simplex.
    calls = {"f": 0}

    def flat(x):
        calls["f"] += 1
        return 100.0

    # in two gains one run from the axis-aligned simplex takes 55 points, fewer than the 64 the
    # problem keeps: the restart's whole path was cached
    p = problem(flat, None, 2, max_evals=200)
    assert opt.run("nelder-mead", p, 0, SETTINGS) == "budget spent"
    assert p.evals == calls["f"] == 200
    # the restarts went elsewhere: more points than one run's 55
    assert len({tuple(h["phi"]) for h in p.history}) > 150


def test_a_method_that_only_revisits_evaluated_points_is_stopped(no_hang, monkeypatch):
    f, fg, calls = quadratic([1.0], [1.0])

    def revisiting(p, rng, settings):
        while True:
            p.value(np.array([0.5]))  # evaluated once, then looked up for ever

    monkeypatch.setitem(opt.RUNNERS, "random", revisiting)
    p = problem(f, fg, 1, max_evals=50)
    p.max_revisits = 1000
    assert opt.run("random", p, 0, SETTINGS).startswith("stalled")
    assert calls["f"] == 1 and p.evals == 1
    # with a wall-time budget, the clock stops a revisiting method at its budget
    p = problem(f, fg, 1, max_evals=None, budget_s=0.2)
    assert opt.run("random", p, 0, SETTINGS) in ("budget spent", "stalled (it only revisits points already evaluated)")
    assert p.elapsed < 30
