"""Which robot takes which target point: the formation's slots assigned from the start.

A formation written as points gives robot i the i-th point. For interchangeable robots that
order is arbitrary, and under a safety filter it decides whether the formation can form at
all: if robots start in a cyclic order other than their targets', reaching them means
passing through one another, which the filter forbids, and the swarm stops in a knot short
of the shape (the safety study's unsettled runs are mostly such knots).

:func:`assign_targets` gives each robot a target so that the sum of squared distances from
the robots' start points to their targets is least, over the permutations and over the
motions the formation is free to make: for a distance formation rotations, reflections and
translations of the target set, for displacement and bearing formations translations only,
and none of these where a global term anchors the formation at the origin. The least sum
of squared distances is the assignment of Turpin, Michael & Kumar (CAPT, IJRR 2014): swapping
the targets of robots i and j changes the sum by 2 (p_i - p_j) . (q_i - q_j), so at the
optimum that product is >= 0 for every pair, and robots moving on straight lines from
starts p to targets q, all leaving and arriving together, stay at least
|p_i - p_j| |q_i - q_j| / sqrt(|p_i - p_j|^2 + |q_i - q_j|^2) apart: robots that drive
roughly straight to their targets need not pass through one another.

The search: for each of ``rotations`` starting angles (and each reflection) it alternates a
linear assignment of the points (SciPy's ``linear_sum_assignment``, the Hungarian method,
O(N^3)) with the best rotation of the target set for that assignment (Procrustes), until
the assignment stops changing; the least sum over all starts wins. Each step lowers the sum,
so every start ends at a local optimum; the starting angles make the global one the usual
outcome (``tests/test_assignment.py`` compares it with brute force over all permutations).

Shapes: starts (N, 2) and targets (N, 2) [m]; the result is an (N,) permutation ``perm``,
robot i taking ``targets[perm[i]]``. NumPy and SciPy only, computed once before a run.
"""

from __future__ import annotations

import numpy as np

#: The most robots a formation may have for its slots to be assigned (the Hungarian method
#: is O(N^3) per try).
MAX_ASSIGNED_ROBOTS = 2000


def _best_rotation(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(2, 2) the rotation R (det +1) minimising sum |dst_i - R src_i|^2, both centred."""
    u, _, vt = np.linalg.svd(src.T @ dst)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return (u @ np.diag([1.0, d]) @ vt).T


def _assign(starts: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, float]:
    from scipy.optimize import linear_sum_assignment

    cost = ((starts[:, None, :] - targets[None, :, :]) ** 2).sum(-1)
    _, perm = linear_sum_assignment(cost)
    return perm, float(cost[np.arange(len(perm)), perm].sum())


def assign_targets(starts, targets, *, rotate: bool = True, translate: bool = True,
                   rotations: int | None = None, max_iter: int = 50) -> np.ndarray:
    """(N,) the permutation giving robot i the target ``targets[perm[i]]`` (module docstring).

    rotate: the target set may rotate and reflect (a distance formation); translate: it may
    move (False where a global term holds it about the origin). rotations: starting angles
    of the search (default 36 up to 50 robots, 8 beyond).
    """
    p = np.asarray(starts, float)
    t = np.asarray(targets, float)
    n = len(p)
    if p.shape != (n, 2) or t.shape != (n, 2):
        raise ValueError(f"starts {p.shape} and targets {t.shape}: give two (N, 2) arrays")
    if n > MAX_ASSIGNED_ROBOTS:
        raise ValueError(f"{n} robots: slots are assigned for at most {MAX_ASSIGNED_ROBOTS}")
    if translate:
        p = p - p.mean(0)
        t = t - t.mean(0)
    if not rotate:
        return _assign(p, t)[0]
    tries = rotations or (36 if n <= 50 else 8)
    best_perm, best = None, np.inf
    for flip in (1.0, -1.0):
        tf = t * np.array([1.0, flip])
        for a in 2.0 * np.pi * np.arange(tries) / tries:
            rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            perm = None
            for _ in range(max_iter):
                new, _ = _assign(p, tf @ rot.T)
                if perm is not None and np.array_equal(new, perm):
                    break
                perm = new
                rot = _best_rotation(tf[perm], p)
            total = float(((p - tf[perm] @ rot.T) ** 2).sum())
            if total < best - 1e-12:
                best_perm, best = perm, total
    return best_perm


def aligned_targets(starts, targets, perm, *, rotate: bool = True,
                    translate: bool = True) -> np.ndarray:
    """(N, 2) targets[perm] moved by the formation's free motion that best fits the starts
    (the points the assignment measured its distances to)."""
    p = np.asarray(starts, float)
    t = np.asarray(targets, float)[np.asarray(perm)]
    pc = p.mean(0) if translate else np.zeros(2)
    tc = t.mean(0) if translate else np.zeros(2)
    if not rotate:
        return t - tc + pc
    best = None
    for flip in (1.0, -1.0):
        tf = (t - tc) * np.array([1.0, flip])
        q = tf @ _best_rotation(tf, p - pc).T + pc
        cost = float(((p - q) ** 2).sum())
        if best is None or cost < best[0]:
            best = (cost, q)
    return best[1]
