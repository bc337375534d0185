"""The Riccati-like equation (45) of the adaptive fuzzy H-infinity controller.

    P A + A^T P + Q - (2/r - 1/rho^2) P B B^T P = 0,                           (45)

    A = I2 kron [[0, 1], [-k2, -k1]],   B = I2 kron [0, 1]^T,   E = [e1, e1', e2, e2'].

With ``c = 2/r - 1/rho^2`` this is

- ``c > 0`` (2 rho^2 > r): the standard continuous algebraic Riccati equation (CARE)
  ``A^T P + P A - P B R^-1 B^T P + Q = 0`` with ``R = c^-1 I2``, solved by
  :func:`scipy.linalg.solve_continuous_are`;
- ``c = 0`` (2 rho^2 = r, within a relative tolerance): the Lyapunov equation
  ``A^T P + P A + Q = 0``, solved by :func:`scipy.linalg.solve_continuous_lyapunov`
  (needs A Hurwitz, i.e. k1 > 0 and k2 > 0);
- ``c < 0``: not allowed by Theorem 1 (2 rho^2 >= r); rejected.

Runs once, outside jit, in float64 NumPy. Every input is checked before solving and the
solution after (symmetric, positive definite, small residual); a failure raises a
``ValueError`` of one line naming the value and the fix.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import linalg

# |2 rho^2 - r| <= RHO_RTOL * r is treated as the Lyapunov case 2 rho^2 = r
RHO_RTOL = 1e-9


def error_matrices(k1: float, k2: float) -> tuple[np.ndarray, np.ndarray]:
    """A (4, 4) and B (4, 2) of the error dynamics (37) for E = [e1, e1', e2, e2']."""
    a = np.array([[0.0, 1.0], [-float(k2), -float(k1)]])
    b = np.array([[0.0], [1.0]])
    return np.kron(np.eye(2), a), np.kron(np.eye(2), b)


def riccati_residual(P, k1: float, k2: float, Q, r: float, rho: float) -> np.ndarray:
    """Left-hand side of (45) at P (4, 4); zero at the solution."""
    A, B = error_matrices(k1, k2)
    P = np.asarray(P, float)
    c = 2.0 / r - 1.0 / rho**2
    return P @ A + A.T @ P + np.asarray(Q, float) - c * P @ B @ B.T @ P


def _check_inputs(k1, k2, Q, r, rho) -> np.ndarray:
    for name, val in (("k1", k1), ("k2", k2), ("r", r), ("rho", rho)):
        if not np.isscalar(val) and np.ndim(val) != 0:
            raise ValueError(f"{name} must be a scalar, got shape {np.shape(val)}")
        if not math.isfinite(float(val)):
            raise ValueError(f"{name}={val} is not finite: give a finite number")
    if float(r) <= 0.0:
        raise ValueError(f"r={r} must be positive: the robust term (42) is -(1/r) B^T P E")
    if float(rho) <= 0.0:
        raise ValueError(f"rho={rho} must be positive: it is the attenuation level of (46)")
    if float(k1) <= 0.0 or float(k2) <= 0.0:
        raise ValueError(
            f"k1={k1}, k2={k2}: both must be positive so that (27) e'' + k1 e' + k2 e = 0 is stable"
        )
    if 2.0 * rho**2 < r * (1.0 - RHO_RTOL):
        raise ValueError(
            f"rho={rho:g} is too small for r={r:g}: need 2*rho^2 >= r, "
            f"i.e. rho >= {math.sqrt(r / 2.0):.3g} (or r <= {2.0 * rho**2:.3g})"
        )
    Q = np.asarray(Q, float)
    if Q.shape != (4, 4):
        raise ValueError(
            f"Q has shape {Q.shape}: it must be (4, 4), weighting E = [e1, e1', e2, e2']"
        )
    if not np.all(np.isfinite(Q)):
        raise ValueError("Q has non-finite entries: give a finite symmetric PSD (4, 4) matrix")
    if not np.allclose(Q, Q.T, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(Q).max())):
        raise ValueError(
            f"Q is not symmetric (max |Q - Q^T| = {np.abs(Q - Q.T).max():.3g}): use (Q + Q^T)/2"
        )
    lam = np.linalg.eigvalsh(0.5 * (Q + Q.T))
    if lam.min() < -1e-12 * max(1.0, abs(lam.max())):
        raise ValueError(
            f"Q is not positive semidefinite (smallest eigenvalue {lam.min():.3g}): "
            "use a PSD matrix such as the identity"
        )
    return 0.5 * (Q + Q.T)


# solutions already computed in this process, keyed by the exact inputs: a sweep's
# variants share their gains, and each scenario check and build asks again
_SOLVED: dict[tuple, np.ndarray] = {}
_SOLVED_MAX = 256


def solve_riccati(
    k1: float = 15.0, k2: float = 4.0, Q=None, r: float = 0.05, rho: float = 0.2
) -> np.ndarray:
    """Solve (45) for P (4, 4), symmetric positive definite.

    k1, k2: gains of (27); Q: (4, 4) symmetric PSD weight (default I4); r > 0: robust
    term weight of (42); rho > 0: attenuation level, 2 rho^2 >= r. A solution is
    remembered per process for the same inputs (a new array is returned each call).
    """
    Q = np.eye(4) if Q is None else Q
    Q = _check_inputs(k1, k2, Q, r, rho)
    k1, k2, r, rho = float(k1), float(k2), float(r), float(rho)
    key = (k1, k2, r, rho, Q.tobytes())
    P = _SOLVED.get(key)
    if P is None:
        P = _solve(k1, k2, Q, r, rho)
        if len(_SOLVED) >= _SOLVED_MAX:
            _SOLVED.clear()
        _SOLVED[key] = P
    return P.copy()


def _solve(k1: float, k2: float, Q: np.ndarray, r: float, rho: float) -> np.ndarray:
    """:func:`solve_riccati` after its input checks: solve, symmetrise, check P."""
    A, B = error_matrices(k1, k2)
    c = 2.0 / r - 1.0 / rho**2
    lyapunov = abs(2.0 * rho**2 - r) <= RHO_RTOL * r
    try:
        if lyapunov:
            method = "Lyapunov"
            P = linalg.solve_continuous_lyapunov(A.T, -Q)
        else:
            method = "CARE"
            P = linalg.solve_continuous_are(A, B, Q, np.eye(2) / c)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(
            f"Riccati equation (45) has no stabilising solution for k1={k1:g}, k2={k2:g}, "
            f"r={r:g}, rho={rho:g} ({exc}); use Q positive definite"
        ) from None
    P = 0.5 * (P + P.T)
    if not np.all(np.isfinite(P)):
        raise ValueError(f"Riccati solution ({method}) is not finite: use Q positive definite")
    lam = np.linalg.eigvalsh(P)
    if lam.min() <= 1e-12 * max(1.0, lam.max()):
        raise ValueError(
            f"Riccati solution ({method}) is not positive definite (smallest eigenvalue "
            f"{lam.min():.3g}): Q must weight every error state; use Q positive definite"
        )
    res = np.abs(riccati_residual(P, k1, k2, Q, r, rho)).max()
    scale = max(1.0, np.abs(Q).max(), np.abs(P).max() * max(1.0, abs(k1), abs(k2)))
    if res > 1e-8 * scale:
        raise ValueError(
            f"Riccati solution ({method}) residual {res:.3g} is too large: the problem is "
            f"ill-conditioned for r={r:g}, rho={rho:g}; move 2*rho^2 away from r or scale Q"
        )
    return P


def btp(P) -> np.ndarray:
    """B^T P (2, 4): the rows of P that the robust term (42) and the adaptation laws use."""
    return np.asarray(P, float)[[1, 3], :]
