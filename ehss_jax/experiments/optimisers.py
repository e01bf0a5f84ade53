"""The tuning methods, behind one budgeted problem: the same loss, batch, bounds and accounting for each.

A :class:`Problem` wraps a training loss over log gains ``phi`` (box ``[lo, hi]``). It
counts what a method spends, keeps the incumbent (the best training loss seen) and its
history, and raises :class:`Exhausted` when the budget is spent: wall time after
compilation (``budget_s``) and/or evaluations of the training batch (``max_evals``, a
gradient counting ``grad_cost`` of them), whichever comes first. Every method only
calls ``value`` (a forward pass) and ``value_and_grad``, so they
all see exactly the same problem and pay the same prices.

Methods (``METHODS``):

* ``gradient``: windowed-sensitivity quasi-Newton descent, steps accepted on the true loss (below).
* ``adam``: Adam (optax) on full-horizon gradients, the earlier tuner, kept to compare.
* ``nelder-mead``: scipy's Nelder-Mead, restarted from the incumbent when it converges (the
  simplex turned where the last run did not improve it).
* ``cmaes``: CMA-ES (the ``cma`` package, bounded), restarted when it stops.
* ``random``: log-uniform random search over the box.
* ``none``: no tuning. The start is scored on the training batch, then validated like any
  method's result. This gives a given design (a shipped gain set, a colleague's gains) the
  same figures as a tuned one, on the same held-out plants. ``make robust-gains`` uses it so
  that a rerun replaces the shipped gains only where it validates better.

The ``gradient`` method. The sensitivity of a long horizon to the gains of a loop that
oscillates, or nearly does, grows like exp(growth * t); its direction is then set by a
few runs' chaotic phase and points nowhere useful (benchmarks/RESULTS.md, issue 12). A
gradient truncated to windows of W samples (``simulate(..., window=W)``) measures how the
gains change the error over the next W samples from where the loop actually is, which
for an oscillating loop is mostly "how much damping"; it is biased but informative. A run
that is linearly unstable (it limit-cycles or chatters against the valve) has no informative pathwise derivative over any window; with
``tune.stability`` its derivative is replaced by the direction that stabilises its
linearised loop (``tune._stabilising``). So:

1. within one window length, BFGS on the windowed gradient field: the first step is the
   normalised gradient times 0.5 (log units, a factor of 1.65), later ones the
   quasi-Newton step (the gains' scales differ by decades), capped at 2 log units;
2. each step is tried at 1, 2 and 4 times its length (up to 2 log units), then
   backtracked (x0.3), on the true, full-horizon loss until it lowers it: a misleading
   gradient costs forward passes, never progress. With ``tune.expand`` (opt-in; the
   shipped tune and robust specs set it), a step whose trial at 1x or longer lowers the
   loss is doubled while each doubling lowers it further, up to 2 log units: the loss is
   smooth at large scale, and a few long steps set the result (benchmarks/RESULTS.md,
   sessions 19 and 20: better on tune_wfc's eight seeds, robust_pid and robust_wfc). Not
   the default, because from a chattering start (gains 20x too high) a doubled sign step
   led PID into a basin where 80 evaluations end at 17 times the loss reached without it,
   with every loop still unstable (tests/test_tune.py, the chattering start). With
   ``tune.batch_trials`` (opt-in) the trials at 1, 2 and 4 times the step are evaluated
   together in one batched forward pass (``Problem.prefetch``), each charged one
   evaluation. It visits the points it would have visited (as long as the batched program
   rounds as the single pass does), plus the trials it would not have needed; three points
   on tune_wfc's 70 runs took 1.7 times one point's time in one run and 3.2 times in another
   (``benchmarks/tune_batch.py``, session 23, a noisy machine). When no
   trial of the quasi-Newton step lowers it, the gradient's sign is tried the same way
   (``sign_step`` log units for every gain alike, ``tune.sign_step``): in a badly
   conditioned valley the quasi-Newton step moves only the gains with large derivatives,
   and its floor can run along gains whose derivatives are a hundredth of theirs (w/FC's
   adaptation gains on tune_wfc, benchmarks/RESULTS.md);
3. two gradient fields, where the problem has a second one (``Problem.fg_alt``: tune's
   plain pathwise gradient beside its stability-informed one): when neither step of the
   field in use lowers the loss, the other field is tried from a fresh quasi-Newton start,
   and the method stays with whichever gave the last step. The stability-informed field
   is right where a run's instability sets its error (a chattering start); the pathwise
   one where the linearisation flags runs that track well (w/FC's designs near the
   optimum: of ten points on tune_wfc the pathwise direction descended further at six,
   benchmarks/RESULTS.md, session 11). A field whose quasi-Newton step failed is suspect
   even where its sign step then lowers the loss, so after a sign step the other field is
   asked too, from a fresh start. (On tune_pid seed 12, sign steps backtracked to a
   hundredth of their length each gained 0.02 %, and as long as they counted as the
   informed field's steps the plain field was never tried; the method stopped 7 % above
   Nelder-Mead in training. benchmarks/RESULTS.md, session 12);
4. continuation: when no step helps (a step under 0.02 log units) or a step gains less
   than 10 %, the window grows 5x, up to the whole horizon, where the gradient is the true
   one (and steps down to 1e-4 are tried). A cycle that ends without improving stops the
   method (converged), otherwise a new cycle starts from the shortest window.

What was tried and dropped (measured in benchmarks/RESULTS.md): a normalised,
RMS-preconditioned gradient step in place of BFGS (slower in curved valleys);
Levenberg-Marquardt on the worst runs' windowed sensitivities (it drove the derivative
gain into a poor basin); full-horizon gradients with Adam (the earlier tuner, method
``adam``); keeping the BFGS estimate across windows and cycles (every step then succeeds,
but they shrink along the CVaR's kinks: tune_wfc 0.139 and 0.119 against 0.048 and 0.034
on two seeds).

Assumption: the loss is a deterministic function of ``phi`` (common random numbers:
the batch fixes every row's noise), so comparing two loss values is meaningful.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .schema import METHODS


class Exhausted(Exception):
    """The budget is spent."""


class Stalled(Exhausted):
    """The method only revisits points it has evaluated: nothing new is computed, so no budget is
    spent and it would never stop by itself (:attr:`Problem.max_revisits`)."""


#: points per batched forward pass (``Problem.f_many``): a line search's trials at 1, 2 and 4 times its step
TRIALS = 3


@dataclass
class Problem:
    """A budgeted training loss over log gains.

    Args:
        f: ``phi -> float`` training loss (forward pass).
        fg: ``(phi, window) -> (float, gradient)``; ``window`` in samples, or None for the
            whole horizon.
        fg_alt: optionally a second gradient field of the same loss, same signature (the
            plain pathwise gradient where ``fg`` is stability-informed); method gradient
            tries it where ``fg``'s steps fail.
        lo, hi: the box in log-gain space.
        phi0: the start.
        grad_cost: forward-pass equivalents charged per gradient evaluation.
        grad_cost_of: optional ``(phi, alt) -> cost``, where the price varies (a gradient from part of
            the batch costs that part of a whole one; ``alt``: of ``fg_alt``).
        grad_cost_alt: the price of ``fg_alt``'s gradient where ``grad_cost_of`` is not given.
        runs: closed loops in one evaluation of the training batch.
        budget_s, max_evals: the budget (None: unbounded; one of them must be set).
        on_checkpoint: called with the problem every ``checkpoint_every_s`` seconds
            (and/or ``checkpoint_every_evals`` evaluations); used to validate the incumbent.
    """

    f: object
    fg: object
    lo: np.ndarray
    hi: np.ndarray
    phi0: np.ndarray
    grad_cost: float
    runs: int
    budget_s: float | None = None
    max_evals: float | None = None
    grad_cost_of: object = None  # (phi, alt) -> the price of the gradient there, where it varies (else grad_cost)
    fg_alt: object = None
    f_many: object = None  # optional [phi] * TRIALS -> [loss]: one batched forward pass (prefetch)
    grad_cost_alt: float | None = None
    n_gradient_alt: int = 0
    n_batched: int = 0  # batched forward passes made by prefetch (each holding 2 or 3 new points)
    starts: list = field(default_factory=list)  # further candidate starts (log gains) besides phi0
    on_checkpoint: object = None
    checkpoint_every_s: float | None = None
    checkpoint_every_evals: float | None = None
    evals: float = 0.0
    n_forward: int = 0
    n_gradient: int = 0
    best_f: float = math.inf
    best_phi: np.ndarray | None = None
    history: list = field(default_factory=list)
    start_index: int = 0  # which candidate start the method began from (0: phi0)
    start_losses: list = field(default_factory=list)
    t0: float = 0.0
    _start_value: tuple | None = None
    _recent: dict = field(default_factory=dict)  # phi bytes -> training loss, the latest evaluations
    _next_ck_s: float = 0.0
    _next_ck_e: float = 0.0
    # A lookup of a point evaluated lately costs nothing, so a method whose path repeats itself
    # (Nelder-Mead restarted from an incumbent it cannot improve, on a flat or rough loss) would
    # spin without ever meeting an evaluation budget. This many lookups in a row with no new
    # evaluation stop it (Stalled); a wall-time budget is checked at every lookup as well.
    max_revisits: int = 20_000
    _revisits: int = 0

    def start(self):
        if self.budget_s is None and self.max_evals is None:
            raise ValueError("a tuning budget needs budget_s or max_evals")
        self.t0 = time.perf_counter()
        self._next_ck_s = self.checkpoint_every_s or math.inf
        self._next_ck_e = self.checkpoint_every_evals or math.inf

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def clip(self, phi) -> np.ndarray:
        return np.clip(np.asarray(phi, dtype=float), self.lo, self.hi)

    def _charge(self, cost: float):
        if (self.budget_s is not None and self.elapsed >= self.budget_s) or \
                (self.max_evals is not None and self.evals + cost > self.max_evals + 1e-9):
            raise Exhausted
        self._revisits = 0  # an evaluation follows: the method is not only revisiting

    def _seen(self, phi, value, kind, window=None, grad_norm=math.nan):
        value = float(value) if np.isfinite(value) else math.inf
        if value < self.best_f:
            self.best_f, self.best_phi = value, phi.copy()
        self.history.append({"kind": kind, "wall_s": self.elapsed, "evaluations": self.evals,
                             "closed_loops": self.evals * self.runs, "train_loss": value,
                             "best_train_loss": self.best_f, "window": -1 if window is None else int(window),
                             "grad_norm": grad_norm, "phi": phi.copy()})
        if self.on_checkpoint is not None and (self.elapsed >= self._next_ck_s or self.evals >= self._next_ck_e):
            t = time.perf_counter()
            self.on_checkpoint(self)
            self.t0 += time.perf_counter() - t  # validation measures; it is not the method's time
            while self.elapsed >= self._next_ck_s:
                self._next_ck_s += self.checkpoint_every_s
            while self.evals >= self._next_ck_e:
                self._next_ck_e += self.checkpoint_every_evals
        return value

    def value(self, phi) -> float:
        """The training loss at ``phi`` (clipped to the box); one evaluation, unless ``phi``
        was evaluated lately (the loss is deterministic: nothing is computed or charged)."""
        phi = self.clip(phi)
        if self._start_value is not None and np.array_equal(phi, self._start_value[0]):
            self._revisit()
            return self._start_value[1]  # the chosen start, already paid for (``run``)
        key = phi.tobytes()
        if key in self._recent:
            self._revisit()
            return self._recent[key]
        self._charge(1.0)
        v = float(self.f(phi))
        self.evals += 1.0
        self.n_forward += 1
        v = self._seen(phi, v, "forward")
        self._remember(key, v)
        return v

    def _revisit(self):
        """A lookup instead of an evaluation: free, but the clock runs, and endless ones stop the method."""
        self._revisits += 1
        if self._revisits > self.max_revisits:
            raise Stalled
        if self.budget_s is not None and self.elapsed >= self.budget_s:
            raise Exhausted

    def _remember(self, key, v):
        """Keep the loss of a lately evaluated point (bytes of phi), the oldest dropped past 64."""
        if len(self._recent) > 64:
            self._recent.pop(next(iter(self._recent)))
        self._recent[key] = v

    def prefetch(self, phis):
        """Evaluate the points of ``phis`` not evaluated lately in one call of ``f_many``, so that
        the ``value`` calls that follow are free. Each new point is charged one evaluation and
        recorded, in order, as if ``value`` had computed it; with no ``f_many``, or a budget
        that cannot pay for every new point, nothing is done (``value`` computes them then).

        Why: at tuning batch sizes XLA's CPU dispatch per fusion, not arithmetic, sets a
        forward pass's time, so points evaluated together can cost less each (three points on
        tune_wfc's 70 runs: 1.7 to 3.2 times one point's time, ``benchmarks/tune_batch.py``;
        benchmarks/RESULTS.md, session 23).
        """
        if self.f_many is None:
            return
        new, keys = [], set()
        for phi in phis:
            phi = self.clip(phi)
            k = phi.tobytes()
            if k in self._recent or k in keys or (
                    self._start_value is not None and np.array_equal(phi, self._start_value[0])):
                continue
            new.append(phi)
            keys.add(k)
        if len(new) < 2:
            return  # one point: value's own call is as cheap
        try:
            self._charge(float(len(new)))
        except Exhausted:
            return
        pad = new + [new[-1]] * (TRIALS - len(new))
        vals = self.f_many(np.stack(pad[:TRIALS]))
        self.n_batched += 1
        for phi, v in zip(new, vals):
            self.evals += 1.0
            self.n_forward += 1
            self._remember(phi.tobytes(), self._seen(phi, float(v), "forward"))

    def value_and_grad(self, phi, window=None, alt=False):
        """(loss, gradient) at ``phi``, of ``fg`` (of ``fg_alt`` with ``alt``); ``grad_cost``
        evaluations (``grad_cost_alt``; ``grad_cost_of(phi, alt)`` where given). Non-finite
        entries are zeroed."""
        phi = self.clip(phi)
        if alt and self.fg_alt is None:
            raise ValueError("this problem has no second gradient field (fg_alt)")
        if self.grad_cost_of is not None:
            cost = float(self.grad_cost_of(phi, alt))
        else:
            cost = self.grad_cost_alt if alt and self.grad_cost_alt is not None else self.grad_cost
        self._charge(cost)
        v, g = (self.fg_alt if alt else self.fg)(phi, window)
        g = np.asarray(g, dtype=float)
        g = np.where(np.isfinite(g), g, 0.0)
        self.evals += cost
        self.n_gradient += 1
        self.n_gradient_alt += int(alt)
        return self._seen(phi, float(v), "gradient_alt" if alt else "gradient", window,
                          float(np.linalg.norm(g))), g


# --- methods: each runs until the budget raises Exhausted (or it converges) -------------

def gradient(p: Problem, rng, settings: dict):
    """Windowed-sensitivity quasi-Newton descent, steps accepted on the true loss (module docstring)."""
    n = settings["horizon_samples"]
    w0 = max(1, min(n, int(settings["window0_samples"])))
    growth, delta0, delta_max = 5, 0.5, 2.0
    sign_step = float(settings.get("sign_step", 0.1))  # log units per gain; 0: off
    switch = p.fg_alt is not None  # a second field to turn to
    # after a sign step rescues a field, ask the other one too (module docstring, item 3); off: tests' counterfactual
    switch_after_sign = switch and bool(settings.get("switch_after_sign", True))
    alt = False  # the field in use: fg, or fg_alt; it stays with whichever last gave a step
    k = len(p.phi0)
    phi = p.clip(p.phi0)
    f = p.value(phi)
    expand = bool(settings.get("expand", False))  # tune.expand: double a step that lowers the loss while it does
    grads = {}  # (phi bytes, window, field) -> gradient: a cycle that returns to a point reuses its fields

    def grad_at(phi, w, alt):
        key = (phi.tobytes(), w, alt)
        if key not in grads:
            if len(grads) > 32:
                grads.pop(next(iter(grads)))
            grads[key] = p.value_and_grad(phi, w, alt=alt)[1]
        return grads[key]

    def search(d):
        """(point, loss) of the first trial of the ray along d (capped at delta_max) that lowers
        the true loss below f, from the current phi, down to the current window's delta_min;
        (None, None) if none does."""
        size = np.linalg.norm(d)
        if size > delta_max:
            d = d * (delta_max / size)
        size = np.linalg.norm(d)
        if p.f_many is not None:  # tune.batch_trials: the likely trials (1x, 2x, 4x) in one pass
            first = [t for t in _ray(size, delta_min, delta_max)][:TRIALS]
            p.prefetch([phi + t * d for t in first if t >= 1.0])
        for t in _ray(size, delta_min, delta_max):
            cand = p.clip(phi + t * d)
            if np.array_equal(cand, phi):
                break  # pinned against the box in this direction
            fc = p.value(cand)
            if fc < f:
                if expand and t >= 1.0:
                    # the loss is smooth at large scale and rough at small (item 2): a step
                    # that lowers it at full length is doubled while each doubling lowers it more
                    t2 = 2.0 * t
                    while t2 * size <= delta_max * (1 + 1e-9):
                        c2 = p.clip(phi + t2 * d)
                        if np.array_equal(c2, cand):
                            break
                        f2 = p.value(c2)
                        if not f2 < fc:
                            break
                        cand, fc, t2 = c2, f2, 2.0 * t2
                return cand, fc
        return None, None

    def fresh(g):
        """A quasi-Newton start: the gradient normalised to delta0 log units."""
        gn = np.linalg.norm(g)
        return np.eye(k) * (delta0 / gn if gn > 0 else 0.0), gn

    def other_field(phi, w, full):
        """(g, H, |g|) of the field not in use, at phi, from a fresh quasi-Newton start."""
        g = grad_at(phi, None if full else w, not alt)
        return (g, *fresh(g))

    while True:
        f_cycle, w = f, w0
        while True:  # one window: BFGS on its gradient field
            full = w >= n
            # A windowed field is biased: below a 2 % step or a 10 % gain its detail is not
            # worth forward passes, and the window grows. The full horizon's is the true one.
            delta_min, slow = (1e-4, 0.0) if full else (0.02, 0.1)
            g = grad_at(phi, None if full else w, alt)
            H, gn = fresh(g)
            moved_here, failed_here = False, set()
            while gn > 0:
                cand, fc = search(-H @ g)
                rescued = False
                if cand is None and sign_step > 0:
                    # per-gain scaling: in a valley whose floor runs along gains with tiny
                    # derivatives (w/FC's adaptation gains), the quasi-Newton step moves
                    # only the steep ones; the gradient's sign moves every gain alike
                    cand, fc = search(-sign_step * np.sign(g))
                    rescued = cand is not None
                if cand is None and switch and (not alt) not in failed_here:
                    # neither step of this field lowers the loss here: the other field, from
                    # a fresh quasi-Newton start (neither is right everywhere: the module docstring)
                    failed_here.add(alt)
                    alt, (g, H, gn) = not alt, other_field(phi, w, full)
                    continue
                if cand is None:
                    break
                failed_here.clear()
                gain = (f - fc) / max(abs(f), 1e-300)
                phi, f, moved_here, s_ = cand, fc, True, cand - phi
                if gain < slow:
                    break  # the window's field has little more to give
                if rescued and switch_after_sign:
                    # this field's quasi-Newton step failed here: ask the other one (item 3)
                    alt, (g, H, gn) = not alt, other_field(phi, w, full)
                    continue
                g_new = grad_at(phi, None if full else w, alt)
                y = g_new - g
                g = g_new
                sy = float(s_ @ y)
                if sy > 1e-12 * np.linalg.norm(s_) * np.linalg.norm(y):
                    rho = 1.0 / sy
                    V = np.eye(k) - rho * np.outer(s_, y)
                    H = V @ H @ V.T + rho * np.outer(s_, s_)
                gn = np.linalg.norm(g)
            if full and not moved_here:
                break
            if not full:
                w = min(w * growth, n)
        if not f < f_cycle:
            return "converged"


def _ray(size: float, delta_min: float, delta_max: float):
    """Step multipliers tried along a direction of length ``size``: 1, then 2 and 4 (up to
    ``delta_max`` log units), then 0.3, 0.09, ... down to ``delta_min``.

    The longer trials are for a stabilising direction (``tune``'s stability-informed
    gradient): a loop that limit-cycles often gets worse before it gets better, its error
    falling only once the step crosses into the stable region (robust_pid: +1.4 % at 0.5 log
    units, -6 % at 1, -36 % at 2; benchmarks/RESULTS.md).
    """
    yield 1.0
    for t in (2.0, 4.0):
        if t * size <= delta_max * (1 + 1e-9):
            yield t
    t = 0.3
    while t * size >= delta_min:
        yield t
        t *= 0.3


def adam(p: Problem, rng, settings: dict):
    """optax Adam (or SGD) on full-horizon gradients: clip, schedule, projection (the earlier tuner)."""
    import jax.numpy as jnp
    import optax

    opt = settings["optax"]
    phi = jnp.asarray(p.clip(p.phi0))
    state = opt.init(phi)
    for _ in range(settings["steps"]):
        _, g = p.value_and_grad(np.asarray(phi))
        updates, state = opt.update(jnp.asarray(g, phi.dtype), state, phi)
        phi = jnp.asarray(p.clip(optax.apply_updates(phi, updates)), phi.dtype)
    p.value(np.asarray(phi))
    return "steps done"


def nelder_mead(p: Problem, rng, settings: dict):
    """scipy Nelder-Mead in log-gain space (clipped to the box), initial simplex +-0.5 per gain,
    restarted from the incumbent whenever it converges.

    A restart from an incumbent the last run did not improve would repeat that run point for
    point (the method is deterministic), spending the budget on points already seen, or
    nothing at all where they are still cached. Its simplex is therefore turned by a random
    rotation (from ``rng``, so reproducible); the first run, and restarts after an
    improvement, keep the axis-aligned simplex."""
    from scipy.optimize import minimize

    x0 = p.clip(p.phi0)
    k = len(x0)
    axes = np.eye(k)
    while True:
        # a vertex past the box's upper bound goes the other way along its axis
        simplex = np.vstack([x0] + [p.clip(x0 + 0.5 * a if np.all(x0 + 0.5 * a <= p.hi) else x0 - 0.5 * a)
                                    for a in axes])
        before = p.best_f
        minimize(p.value, x0, method="Nelder-Mead",
                 options={"initial_simplex": simplex, "xatol": 1e-4, "fatol": 1e-7, "maxfev": 10**9})
        x0 = p.best_phi.copy()
        if p.best_f < before:
            axes = np.eye(k)
        else:
            q, r = np.linalg.qr(rng.normal(size=(k, k)))
            axes = (q * np.sign(np.diag(r))).T  # rows: a uniformly random orthonormal frame


def cmaes(p: Problem, rng, settings: dict):
    """CMA-ES (``cma``), sigma0 0.5 in log units, bounded by the box, restarted when it stops; with
    ``Problem.f_many`` (``tune.batch_trials``) each population is evaluated in batched passes."""
    import cma

    x0 = p.clip(p.phi0)
    seed = int(rng.integers(1, 2**31 - 1))
    while True:
        es = cma.CMAEvolutionStrategy(x0, 0.5, {"bounds": [list(p.lo), list(p.hi)], "seed": seed,
                                                "verbose": -9, "tolfun": 1e-9})
        while not es.stop():
            xs = es.ask()
            for i in range(0, len(xs), TRIALS):  # tune.batch_trials: the population in batched passes
                p.prefetch(xs[i:i + TRIALS])
            es.tell(xs, [p.value(x) for x in xs])
        x0, seed = p.best_phi.copy(), seed + 1


def random_search(p: Problem, rng, settings: dict):
    """The start, then points log-uniform over the box."""
    p.value(p.phi0)
    while True:
        p.value(rng.uniform(p.lo, p.hi))


def evaluate_only(p: Problem, rng, settings: dict):
    """The start, scored on the training batch; nothing is tuned (method ``none``)."""
    p.value(p.phi0)
    return "evaluated (no tuning)"


RUNNERS = {"gradient": gradient, "adam": adam, "nelder-mead": nelder_mead, "cmaes": cmaes, "random": random_search,
           "none": evaluate_only}


def run(method: str, problem: Problem, seed: int, settings: dict) -> str:
    """Run ``method`` on ``problem`` until its budget is spent (or it converges); returns why it stopped."""
    if method not in RUNNERS:
        raise ValueError(f"unknown method {method!r}; allowed: {', '.join(METHODS)}")
    problem.start()
    try:
        if problem.starts:  # the best candidate start on the training batch, each one paid for
            cands = [problem.clip(problem.phi0)] + [problem.clip(s) for s in problem.starts]
            problem.start_losses = [problem.value(c) for c in cands]
            problem.start_index = int(np.argmin(problem.start_losses))
            problem.phi0 = cands[problem.start_index]
            problem._start_value = (problem.phi0, problem.start_losses[problem.start_index])
        return RUNNERS[method](problem, np.random.default_rng(seed), settings)
    except Stalled:
        return "stalled (it only revisits points already evaluated)"
    except Exhausted:
        return "budget spent"
