"""Grids and sampling designs for sweeps.

A sweep's varied parameters are either grid axes (explicit ``values``, ``linspace`` or
``logspace``), combined as a full cross product, or distributions, sampled jointly with one
design: plain pseudo-random, Latin hypercube or scrambled Sobol from
``scipy.stats.qmc``. A design yields points in the unit cube; each coordinate is mapped
through its distribution's inverse CDF, so every design works with every distribution.
Everything here runs once on the host, independent of how the sweep is later chunked.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import stats
from scipy.stats import qmc

DESIGNS = ("random", "lhs", "sobol", "saltelli")
DISTRIBUTIONS = ("uniform", "loguniform", "normal", "truncnormal", "lognormal")

# required and optional arguments of each distribution
DIST_ARGS = {
    "uniform": ("low", "high"),
    "loguniform": ("low", "high"),
    "normal": ("mean", "std"),
    "truncnormal": ("mean", "std", "low", "high"),
    "lognormal": ("median", "sigma"),
}


class Distribution(NamedTuple):
    kind: str
    args: dict

    def ppf(self, u: np.ndarray) -> np.ndarray:
        """Inverse CDF at u in [0, 1)."""
        a = self.args
        # keep u strictly inside (0, 1): inverse CDFs of unbounded laws are infinite at the ends
        u = np.clip(u, 1e-12, 1.0 - 1e-12)
        if self.kind == "uniform":
            return a["low"] + u * (a["high"] - a["low"])
        if self.kind == "loguniform":
            lo, hi = math.log(a["low"]), math.log(a["high"])
            return np.exp(lo + u * (hi - lo))
        if self.kind == "normal":
            return stats.norm.ppf(u, loc=a["mean"], scale=a["std"])
        if self.kind == "truncnormal":
            lo = (a["low"] - a["mean"]) / a["std"]
            hi = (a["high"] - a["mean"]) / a["std"]
            return stats.truncnorm.ppf(u, lo, hi, loc=a["mean"], scale=a["std"])
        if self.kind == "lognormal":
            return stats.lognorm.ppf(u, s=a["sigma"], scale=a["median"])
        raise ValueError(self.kind)

    def support(self) -> tuple[float, float]:
        """(lowest, highest) value the distribution can produce."""
        a = self.args
        if self.kind in ("uniform", "loguniform", "truncnormal"):
            return a["low"], a["high"]
        if self.kind == "lognormal":
            return 0.0, math.inf
        return -math.inf, math.inf


def sobol_prefix(d: int, n: int, seed: int) -> np.ndarray:
    """The first n points of a seeded, scrambled Sobol' sequence in d dimensions.

    The same points as ``qmc.Sobol(d, scramble=True, seed=seed).random(n)``. Balance is best
    for powers of two, but any n is a valid prefix, and scipy's warning about it says nothing
    to a user. It is avoided, not suppressed: ``warnings.catch_warnings`` is not thread-safe,
    and a sweep draws plants on its compile-ahead thread too, so a suppression on one thread
    can let the warning through on the other (the likely way it reached the test suite's
    output). scipy warns only on a first draw of a size that is not a power of two, so the
    first point is drawn alone.
    """
    eng = qmc.Sobol(d, scramble=True, seed=seed)
    if n <= 1:
        return eng.random(n)
    return np.concatenate([eng.random(1), eng.random(n - 1)])


def unit_design(design: str, n: int, d: int, seed: int) -> np.ndarray:
    """n points in [0, 1)^d from a seeded design (d = 0 gives an (n, 0) array)."""
    if d == 0:
        return np.zeros((n, 0))
    if design == "random":
        return np.random.default_rng(seed).random((n, d))
    if design == "lhs":
        return qmc.LatinHypercube(d, seed=seed).random(n)
    if design == "sobol":
        return sobol_prefix(d, n, seed)
    if design == "saltelli":
        if n % (d + 2):
            raise ValueError(f"a Saltelli design has a multiple of d + 2 = {d + 2} points, got {n}")
        return saltelli(n // (d + 2), d, seed)
    raise ValueError(design)


def saltelli(n_base: int, d: int, seed: int) -> np.ndarray:
    """Saltelli's design for first-order and total Sobol indices: n_base * (d + 2) points.

    Rows are the blocks ``[A; B; AB_1; ...; AB_d]`` of ``n_base`` rows each, where A and B
    are the two halves of one scrambled Sobol' sample in 2d dimensions and AB_i is A with
    its column i taken from B.

    References:
        A. Saltelli et al., "Variance based sensitivity analysis of model output. Design and
        estimator for the total sensitivity index", Comput. Phys. Commun. 181, 2010.
    """
    base = sobol_prefix(2 * d, n_base, seed)
    A, B = base[:, :d], base[:, d:]
    blocks = [A, B]
    for i in range(d):
        AB = A.copy()
        AB[:, i] = B[:, i]
        blocks.append(AB)
    return np.concatenate(blocks)


def grid_values(kind: str, arg) -> np.ndarray:
    """Axis values of a grid: ``values`` (a list), ``linspace``/``logspace`` ([start, stop, num])."""
    if kind == "values":
        return np.asarray(arg, dtype=float)
    start, stop, num = arg
    if kind == "linspace":
        return np.linspace(start, stop, int(num))
    if kind == "logspace":  # start and stop are the values themselves, not exponents
        return np.geomspace(start, stop, int(num))
    raise ValueError(kind)
