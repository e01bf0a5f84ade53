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


def test_a_step_accepted_at_full_length_is_doubled_while_it_descends():
    # f falls along the ray up to x = 1.7; from 0 with an accepted step of 0.25 the doublings
    # reach 0.5, 1.0 and 2.0, each lower than the last, and 4.0 is past the cap of 2 log units
    f, _, calls = quadratic([1.7], [1.0])
    p = problem(f, None, 1)
    p.start()
    cand, fc = opt._extend(p, np.zeros(1), np.array([0.25]), np.array([0.25]), f(np.array([0.25])), 2.0)
    np.testing.assert_allclose(cand, [2.0])
    assert math.isclose(fc, 0.09)
    assert p.n_forward == 3


def test_the_extension_stops_at_the_first_rise():
    f, _, calls = quadratic([0.7], [1.0])
    p = problem(f, None, 1)
    p.start()
    cand, fc = opt._extend(p, np.zeros(1), np.array([0.5]), np.array([0.5]), f(np.array([0.5])), 2.0)
    np.testing.assert_allclose(cand, [0.5])  # f(1.0) = 0.09 > f(0.5) = 0.04: one pass spent, no move
    assert p.n_forward == 1


def test_backtracking_lands_on_the_minimum_of_a_quadratic_in_one_trial():
    # f = (x - 0.3)^2 from 0 along d = 1 (slope -0.6): the full step is worse (f 0.49, a rise
    # of over 10 %, so no longer step is tried); the quadratic through f(0), the slope and f(1)
    # has its minimum at 0.3
    f, _, _ = quadratic([0.3], [1.0])
    p = problem(f, None, 1)
    p.start()
    cand, fc = opt._search(p, np.zeros(1), 0.09, np.array([1.0]), -0.6, 1e-4, 2.0)
    np.testing.assert_allclose(cand, [0.3], atol=1e-12)
    assert fc < 1e-20 and p.n_forward == 2


def test_a_plateau_before_a_drop_is_crossed_by_a_longer_step():
    # a stabilising direction: the loss rises by 5 % over the first log unit, then falls (the
    # loop crosses into the stable region); backtracking alone would never find the drop
    p = problem(lambda x: 1.0 + 0.05 * float(x[0]) if x[0] < 1.5 else 0.5, None, 1)
    p.start()
    cand, fc = opt._search(p, np.zeros(1), 1.0, np.array([1.0]), -0.1, 1e-4, 2.0)
    np.testing.assert_allclose(cand, [2.0])
    assert fc == 0.5 and p.n_forward == 2


def test_a_point_evaluated_lately_is_neither_recomputed_nor_charged():
    f, fg, calls = quadratic([1.0], [1.0])
    p = problem(f, fg, 1)
    p.start()
    assert p.value(np.array([0.25])) == p.value(np.array([0.25]))
    assert calls["f"] == 1 and p.evals == 1.0


def test_a_search_from_the_minimum_gives_up_within_its_smallest_step():
    f, _, _ = quadratic([0.0], [1.0])
    p = problem(f, None, 1)
    p.start()
    assert opt._search(p, np.zeros(1), 0.0, np.array([0.5]), -1e-3, 1e-4, 2.0) is None
    # 1, 2 and 4 times, then at least halving from 0.5 down to 1e-4 log units: at most 3 + 13 passes
    assert 2 <= p.n_forward <= 3 + int(np.ceil(np.log2(0.5 / 1e-4)))


def test_a_box_pinned_start_does_not_loop():
    # the minimum lies outside the box: the method must stop on the bound, not spin
    f, fg, _ = quadratic([20.0, 0.0], [1.0, 1.0])
    p = problem(f, fg, 2, max_evals=300)
    opt.run("gradient", p, 0, SETTINGS)
    np.testing.assert_allclose(p.best_phi, [10.0, 0.0], atol=1e-3)
