"""The uncertainty models: the Gaussian-process posterior variance (the paper's Eq. 4) and the public code's
shortcut, as pure functions over plain arrays.

Geometry: cell ``(r, c)`` is the point with integer coordinates ``(r, c)``; samples sit at continuous
positions ``(row, col)``. The kernel is Matérn with unit amplitude,

    nu = 0.5:  k(d) = exp(-d / l)
    nu = 1.5:  k(d) = (1 + a) exp(-a),            a = sqrt(3) d / l
    nu = 2.5:  k(d) = (1 + a + a^2 / 3) exp(-a),  a = sqrt(5) d / l

Exact incremental GP (``gp_conditional`` + ``gp_commit``)
----------------------------------------------------------
With samples ``D`` and ``K = k(D, D) + noise * I = L L^T`` the posterior variance of cell ``a`` is
``1 - sum_j W[j, a]^2`` with ``W = L^-1 k(D, X)``. A new sample at ``x`` adds one row to ``L`` and ``W``:

    v = L^-1 k(D, x)                 (triangular solve)
    s = 1 + noise - v.v              (posterior variance at x, plus noise)
    C(a) = k(a, x) - W[:, a].v       (posterior covariance of cell a with x)
    W[m, a] = C(a) / sqrt(s);  L[m, :] = (v, sqrt(s));  var(a) -= C(a)^2 / s

Row ``j`` of ``W`` is the posterior covariance of sample ``j`` with the map (given the earlier samples),
scaled; like the kernel it vanishes beyond a few lengthscales. We use that: every quantity is computed
only within ``radius`` of the new sample, the distance beyond which the kernel is below
``kernel_cutoff`` (1e-9 by default: 10.2 cells at nu 1.5, l 0.75). Entries outside are exact zeros of the
stored rows, so the cost of a sample is O(samples near x * cells near x), independent of the map's size
and growing at most linearly with the number of samples taken. Tests check the result against a direct
dense solve of Eq. 4 to 1e-8 on random trajectories (``posterior_variance_dense``).

Legacy model (``legacy_conditional`` / ``legacy_commit``)
---------------------------------------------------------
The map starts at 1 on water; each sample subtracts ``0.75 * k(x, a)`` from every water cell, clipped at 0.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

LEGACY_FACTOR = 0.75  # (1 - 0.25) in the public code

# The kernels' arguments, in named bundles (numba passes a namedtuple's fields as its own arguments).
Kernel = namedtuple("Kernel", "nu lengthscale noise radius")
"""The Matern kernel (``nu``, ``lengthscale``), the sample noise and the radius of a sample's window."""
Samples = namedtuple("Samples", "L W pos")
"""One lake's GP samples: the Cholesky factor ``L (M, M)``, ``W = L^-1 k(D, X)`` ``(M, n_water)`` and the
positions ``pos (M, 2)``; the first ``m`` rows are in use."""
Window = namedtuple("Window", "idx k cov near v")
"""One sample's work space: the water cells of its window ``idx``, their kernel values ``k`` and
covariances ``cov`` (``n_water`` long each), the nearby samples ``near`` and their solve ``v`` (``M`` each)."""


@njit(cache=True, inline="always")
def matern(d: float, nu: float, lengthscale: float) -> float:
    """Matérn kernel of unit amplitude at distance ``d`` (cells)."""
    if nu == 0.5:
        return math.exp(-d / lengthscale)
    if nu == 1.5:
        a = math.sqrt(3.0) * d / lengthscale
        return (1.0 + a) * math.exp(-a)
    a = math.sqrt(5.0) * d / lengthscale
    return (1.0 + a + a * a / 3.0) * math.exp(-a)


def matern_matrix(a: np.ndarray, b: np.ndarray, nu: float, lengthscale: float) -> np.ndarray:
    """Dense kernel matrix between point sets ``a (n, 2)`` and ``b (m, 2)`` -> ``(n, m)`` (numpy, for references)."""
    d = np.sqrt(((np.asarray(a, float)[:, None, :] - np.asarray(b, float)[None, :, :]) ** 2).sum(-1))
    if nu == 0.5:
        return np.exp(-d / lengthscale)
    if nu == 1.5:
        s = np.sqrt(3.0) * d / lengthscale
        return (1.0 + s) * np.exp(-s)
    s = np.sqrt(5.0) * d / lengthscale
    return (1.0 + s + s * s / 3.0) * np.exp(-s)


def kernel_radius(nu: float, lengthscale: float, cutoff: float) -> float:
    """Smallest distance (cells) beyond which ``k < cutoff`` (the kernel decreases monotonically)."""
    lo, hi = 0.0, lengthscale
    while matern(hi, nu, lengthscale) >= cutoff:
        hi *= 2.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if matern(mid, nu, lengthscale) >= cutoff:
            lo = mid
        else:
            hi = mid
    return hi


def single_sample_reduction(nu: float, lengthscale: float, noise: float, cutoff: float) -> float:
    """The GP model's reward normaliser: the reduction of the variance sum that one sample at a cell point
    makes when nothing else was sampled and no land is near (an infinite open-water lattice):
    ``sum over integer offsets o of k(|o|)^2 / (1 + noise)``."""
    r = int(math.ceil(kernel_radius(nu, lengthscale, cutoff))) + 1
    o = np.arange(-r, r + 1, dtype=float)
    k = matern_matrix(np.zeros((1, 2)), np.stack(np.meshgrid(o, o, indexing="ij"), -1).reshape(-1, 2), nu,
                      lengthscale)
    return float((k**2).sum() / (1.0 + noise))


def legacy_normaliser(nu: float, lengthscale: float, cutoff: float) -> float:
    """The public code's constant: ``sum over cells x of clip(k(p + (1, 0), x) - k(p, x), 0, 1)`` for an
    interior point ``p`` (about 1.786 at nu 1.5, l 0.75)."""
    r = int(math.ceil(kernel_radius(nu, lengthscale, cutoff))) + 2
    o = np.arange(-r, r + 1, dtype=float)
    grid = np.stack(np.meshgrid(o, o, indexing="ij"), -1).reshape(-1, 2)
    k0 = matern_matrix(np.zeros((1, 2)), grid, nu, lengthscale)[0]
    k1 = matern_matrix(np.array([[1.0, 0.0]]), grid, nu, lengthscale)[0]
    return float(np.clip(k1 - k0, 0.0, 1.0).sum())


# ----------------------------------------------------------------------------------------------------------
# Local window of water cells around a point.


@njit(cache=True)
def window(x0: float, x1: float, cell_index: np.ndarray, kernel: Kernel, win: Window) -> int:
    """Fill ``win.idx`` with the water-cell indices within ``kernel.radius`` of ``(x0, x1)`` and ``win.k`` with
    their kernel values; return how many."""
    radius = kernel.radius
    height, width = cell_index.shape
    r_lo = max(0, int(math.floor(x0 - radius)))
    r_hi = min(height - 1, int(math.ceil(x0 + radius)))
    c_lo = max(0, int(math.floor(x1 - radius)))
    c_hi = min(width - 1, int(math.ceil(x1 + radius)))
    n = 0
    for r in range(r_lo, r_hi + 1):
        for c in range(c_lo, c_hi + 1):
            idx = cell_index[r, c]
            if idx >= 0:
                d = math.sqrt((r - x0) ** 2 + (c - x1) ** 2)
                if d <= radius:
                    win.idx[n] = idx
                    win.k[n] = matern(d, kernel.nu, kernel.lengthscale)
                    n += 1
    return n


# ----------------------------------------------------------------------------------------------------------
# Exact GP, incremental.


@njit(cache=True, inline="always")
def _forward_substitution(L: np.ndarray, near: np.ndarray, v: np.ndarray, n_near: int, s: float) -> float:
    """``v[:n_near] <- L^-1 v`` restricted to the nearby samples ``near`` (the others' terms vanish); returns
    ``s - v.v``. Eight rows at a time: their sums over the rows solved before the block are eight independent
    chains through one pass (the row-by-row loop waits on each subtraction), then the triangle inside the
    block row by row. Every entry's subtractions run in the same order as row by row: the same bits."""
    t = 0
    while t + 8 <= n_near:
        l0, l1, l2, l3 = L[near[t]], L[near[t + 1]], L[near[t + 2]], L[near[t + 3]]
        l4, l5, l6, l7 = L[near[t + 4]], L[near[t + 5]], L[near[t + 6]], L[near[t + 7]]
        a0, a1, a2, a3, a4, a5, a6, a7 = v[t], v[t + 1], v[t + 2], v[t + 3], v[t + 4], v[t + 5], v[t + 6], v[t + 7]
        for u in range(t):
            q = near[u]
            vu = v[u]
            a0 -= l0[q] * vu
            a1 -= l1[q] * vu
            a2 -= l2[q] * vu
            a3 -= l3[q] * vu
            a4 -= l4[q] * vu
            a5 -= l5[q] * vu
            a6 -= l6[q] * vu
            a7 -= l7[q] * vu
        v[t], v[t + 1], v[t + 2], v[t + 3], v[t + 4], v[t + 5], v[t + 6], v[t + 7] = a0, a1, a2, a3, a4, a5, a6, a7
        first = t
        while t < first + 8:  # the triangle inside the block
            t = _substitute_from(L, near, v, t, first)
            s -= v[t - 1] * v[t - 1]
    while t < n_near:  # the rows after the last block, one by one
        t = _substitute_from(L, near, v, t, 0)
        s -= v[t - 1] * v[t - 1]
    return s


@njit(cache=True, inline="always")
def _substitute_from(L: np.ndarray, near: np.ndarray, v: np.ndarray, t: int, first: int) -> int:
    """Finish entry ``t`` of the substitution: subtract the terms of rows ``first .. t-1`` (those before
    ``first`` are in ``v[t]`` already) and divide by the diagonal; returns ``t + 1``."""
    j = near[t]
    acc = v[t]
    for u in range(first, t):
        acc -= L[j, near[u]] * v[u]
    v[t] = acc / L[j, j]
    return t + 1


@njit(cache=True, inline="always")
def _subtract_8_rows(cov: np.ndarray, win_idx: np.ndarray, n_win: int, W: np.ndarray, near: np.ndarray,
                     v: np.ndarray, t: int) -> None:
    r0, r1, r2, r3 = W[near[t]], W[near[t + 1]], W[near[t + 2]], W[near[t + 3]]
    r4, r5, r6, r7 = W[near[t + 4]], W[near[t + 5]], W[near[t + 6]], W[near[t + 7]]
    b0, b1, b2, b3, b4, b5, b6, b7 = v[t], v[t + 1], v[t + 2], v[t + 3], v[t + 4], v[t + 5], v[t + 6], v[t + 7]
    for w in range(n_win):
        a = win_idx[w]
        c = cov[w]
        c -= r0[a] * b0
        c -= r1[a] * b1
        c -= r2[a] * b2
        c -= r3[a] * b3
        c -= r4[a] * b4
        c -= r5[a] * b5
        c -= r6[a] * b6
        c -= r7[a] * b7
        cov[w] = c


@njit(cache=True, inline="always")
def _subtract_row(cov: np.ndarray, win_idx: np.ndarray, n_win: int, row: np.ndarray, a: float) -> None:
    for w in range(n_win):
        cov[w] -= row[win_idx[w]] * a


@njit(cache=True, inline="always")
def _covariances(W: np.ndarray, near: np.ndarray, v: np.ndarray, n_near: int, win: Window, n_win: int) -> None:
    """``win.cov[w] = win.k[w] - sum_t W[near[t], win.idx[w]] v[t]``. Eight rows of ``W`` a pass (then the
    rest one by one): each cell's covariance is loaded and stored once per eight rows instead of once per row,
    and its subtractions run in the same order as row by row (the same bits)."""
    win_idx, cov = win.idx, win.cov
    for w in range(n_win):
        cov[w] = win.k[w]
    t = 0
    while t + 8 <= n_near:
        _subtract_8_rows(cov, win_idx, n_win, W, near, v, t)
        t += 8
    for u in range(t, n_near):
        _subtract_row(cov, win_idx, n_win, W[near[u]], v[u])


@njit(cache=True)
def gp_conditional(gp: Samples, m: int, x0: float, x1: float, kernel: Kernel, win: Window,
                   n_win: int) -> tuple[int, float]:
    """Posterior covariance of a new sample at ``(x0, x1)`` with the ``n_win`` water cells of its window
    (``win.idx``, kernel values ``win.k``, from ``window``), given the ``m`` samples in ``gp.pos[:m]``.

    Writes the covariances into ``win.cov[:n_win]`` and the solve into ``win.near`` (indices of the samples
    within the radius) and ``win.v``; returns ``(n_near, s)`` with ``s = posterior variance at x + noise``.
    The variance reduction this sample makes at window cell ``w`` is ``cov[w]^2 / s``."""
    spos, near, v = gp.pos, win.near, win.v
    noise = kernel.noise
    n_near = 0
    r2 = kernel.radius * kernel.radius
    for j in range(m):
        d2 = (spos[j, 0] - x0) ** 2 + (spos[j, 1] - x1) ** 2
        if d2 <= r2:
            near[n_near] = j
            v[n_near] = matern(math.sqrt(d2), kernel.nu, kernel.lengthscale)
            n_near += 1
    s = _forward_substitution(gp.L, near, v, n_near, 1.0 + noise)
    _covariances(gp.W, near, v, n_near, win, n_win)
    if s < noise:  # rounding guard: the posterior variance is never negative
        s = noise
    return n_near, s


@njit(cache=True)
def gp_extend(gp: Samples, row: int, x0: float, x1: float, kernel: Kernel, win: Window, n_win: int, n_near: int,
              s: float) -> tuple[int, float]:
    """Update a conditional from ``gp_conditional`` for one more sample, number ``row`` (committed after it
    was computed): one more step of the forward substitution and a rank-one correction of ``win.cov``.
    Returns the new ``(n_near, s)``."""
    L, near, v, cov = gp.L, win.near, win.v, win.cov
    d = math.sqrt((gp.pos[row, 0] - x0) ** 2 + (gp.pos[row, 1] - x1) ** 2)
    acc = matern(d, kernel.nu, kernel.lengthscale)
    for u in range(n_near):
        acc -= L[row, near[u]] * v[u]
    acc /= L[row, row]
    near[n_near] = row
    v[n_near] = acc
    s -= acc * acc
    _subtract_row(cov, win.idx, n_win, gp.W[row], acc)
    if s < kernel.noise:
        s = kernel.noise
    return n_near + 1, s


@njit(cache=True)
def gp_commit(var: np.ndarray, gp: Samples, m: int, x0: float, x1: float, win: Window, n_win: int, n_near: int,
              s: float) -> float:
    """Add the sample prepared by ``gp_conditional`` as number ``m``; return the variance reduction."""
    L, W = gp.L, gp.W
    l_mm = math.sqrt(s)
    L[m, : m + 1] = 0.0
    for t in range(n_near):
        L[m, win.near[t]] = win.v[t]
    L[m, m] = l_mm
    W[m, :] = 0.0
    reduction = 0.0
    for w in range(n_win):
        a = win.idx[w]
        value = win.cov[w] / l_mm
        W[m, a] = value
        new = var[a] - value * value
        if new < 0.0:
            new = 0.0
        reduction += var[a] - new
        var[a] = new
    gp.pos[m, 0] = x0
    gp.pos[m, 1] = x1
    return reduction


# ----------------------------------------------------------------------------------------------------------
# Legacy shortcut.


@njit(cache=True)
def legacy_reduction(var: np.ndarray, win: Window, n_win: int) -> float:
    total = 0.0
    for w in range(n_win):
        total += min(var[win.idx[w]], LEGACY_FACTOR * win.k[w])
    return total


@njit(cache=True)
def legacy_commit(var: np.ndarray, win: Window, n_win: int) -> float:
    total = 0.0
    for w in range(n_win):
        a = win.idx[w]
        new = max(0.0, var[a] - LEGACY_FACTOR * win.k[w])
        total += var[a] - new
        var[a] = new
    return total


# ----------------------------------------------------------------------------------------------------------
# Slow, obviously right references (tests).


def posterior_variance_dense(cells: np.ndarray, samples: np.ndarray, nu: float, lengthscale: float,
                             noise: float) -> np.ndarray:
    """Eq. 4 by a direct dense solve: ``diag(K_XX - K_XD (K_DD + noise I)^-1 K_DX)`` -> ``(n_cells,)``."""
    samples = np.asarray(samples, float).reshape(-1, 2)
    if samples.shape[0] == 0:
        return np.ones(len(cells))
    k_xd = matern_matrix(cells, samples, nu, lengthscale)
    k_dd = matern_matrix(samples, samples, nu, lengthscale) + noise * np.eye(len(samples))
    solved = np.linalg.solve(k_dd, k_xd.T)
    return 1.0 - np.einsum("ij,ji->i", k_xd, solved)


def legacy_map_dense(cells: np.ndarray, samples: np.ndarray, nu: float, lengthscale: float) -> np.ndarray:
    """The legacy map after the given samples, computed over every cell (no window)."""
    out = np.ones(len(cells))
    for x in np.asarray(samples, float).reshape(-1, 2):
        out = np.clip(out - LEGACY_FACTOR * matern_matrix(cells, x[None], nu, lengthscale)[:, 0], 0.0, 1.0)
    return out
