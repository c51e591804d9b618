"""A small dense damped Cholesky solve on the device, for the body solvers' normal equations.

The body fit and the body refinement both solve (A + λ(diag A + floor) + ε) δ = −g over a few
dozen to ~110 unknowns (pose, shape, translation), with some unknowns held (``active`` = 0:
their rows and columns are replaced by the identity, their step is 0). At that size one thread
is the cheapest way on any backend: a Cholesky of U³/6 ≈ 2·10⁵ multiply-adds, no launch per
column and no host round trip.
"""

import numpy as np
import taichi as ti


@ti.func
def ti_masked_cholesky_solve(A: ti.template(), g: ti.template(), active: ti.template(), L: ti.template(),
                             delta: ti.template(), U: ti.template(), lam, floor, eps):
    """δ from (A + λ(diag A + floor) + ε on the diagonal) δ = −g, serially (call it from one thread).

    ``A`` (U, U), ``g`` (U,), ``L`` (U, U) scratch and ``delta`` (U,) are f64 fields; ``active``
    (U,) i32: 0 holds that unknown (identity row and column, δ = 0). Returns 1, or 0 when a pivot
    is not positive (or NaN): δ is then 0.
    """
    for a in range(U):
        for b in range(U):
            m = A[a, b]
            if active[a] == 0 or active[b] == 0:
                m = 0.0
                if a == b:
                    m = 1.0
            elif a == b:
                m = m + lam * (m + floor) + eps
            L[a, b] = m
    ok = 1
    for j in range(U):
        if ok == 1:
            s = L[j, j]
            for k in range(j):
                s -= L[j, k] * L[j, k]
            if s <= 1e-30 or s != s:
                ok = 0
            else:
                d = ti.sqrt(s)
                L[j, j] = d
                for i in range(j + 1, U):
                    t = L[i, j]
                    for k in range(j):
                        t -= L[i, k] * L[j, k]
                    L[i, j] = t / d
    if ok == 1:
        for i in range(U):       # forward: L y = −g
            t = -g[i]
            if active[i] == 0:
                t = 0.0
            for k in range(i):
                t -= L[i, k] * delta[k]
            delta[i] = t / L[i, i]
        for ii in range(U):      # backward: Lᵀ δ = y
            i = U - 1 - ii
            t = delta[i]
            for k in range(i + 1, U):
                t -= L[k, i] * delta[k]
            delta[i] = t / L[i, i]
    else:
        for i in range(U):
            delta[i] = 0.0
    return ok


def np_masked_cholesky_solve(A, g, active, lam, floor, eps):
    """Twin of ``ti_masked_cholesky_solve`` (float64 numpy): (δ (U,), ok)."""
    A = np.asarray(A, np.float64)
    g = np.asarray(g, np.float64)
    act = np.asarray(active) != 0
    M = A + np.diag(lam * (np.diag(A) + floor) + eps)
    M[~act, :] = 0.0
    M[:, ~act] = 0.0
    M[~act, ~act] = 1.0
    rhs = np.where(act, -g, 0.0)
    try:
        np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return np.zeros_like(g), 0
    return np.linalg.solve(M, rhs), 1
