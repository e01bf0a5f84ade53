"""Variance-based sensitivity: first-order and total Sobol indices from a Saltelli design.

Estimators of Saltelli et al. (2010), table 2: first order (b) and total (f, Jansen):

    S_i  = mean(f_B * (f_ABi - f_A)) / V
    ST_i = mean((f_A - f_ABi)^2) / (2 V)

with V the variance of the pooled outputs of A and B.

References:
    A. Saltelli et al., Comput. Phys. Commun. 181 (2010) 259-270.
"""

from __future__ import annotations

import numpy as np


def sobol_indices(f: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray]:
    """(S, ST), each of length d, from outputs ``f`` ordered as ``sampling.saltelli`` rows."""
    f = np.asarray(f, dtype=float)
    n = f.size // (d + 2)
    if f.size != n * (d + 2) or n < 2:
        raise ValueError(f"expected n * (d + 2) outputs with n >= 2, got {f.size} for d = {d}")
    fA, fB = f[:n], f[n:2 * n]
    V = np.var(np.concatenate([fA, fB]))
    S, ST = np.zeros(d), np.zeros(d)
    for i in range(d):
        fABi = f[(2 + i) * n:(3 + i) * n]
        S[i] = np.mean(fB * (fABi - fA)) / V
        ST[i] = 0.5 * np.mean((fA - fABi) ** 2) / V
    return S, ST
