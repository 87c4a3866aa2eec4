"""Small dense linear algebra for discretising observers at construction time."""

from __future__ import annotations

import numpy as np


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a Taylor series.

    Used only at construction on matrices of a few rows, so clarity beats
    speed; accurate to double precision for ||a|| up to thousands.
    """
    a = np.asarray(a, dtype=float)
    norm = np.linalg.norm(a, ord=np.inf)
    s = max(0, int(np.ceil(np.log2(norm))) + 1) if norm > 0.5 else 0
    scaled = a / (2.0**s)
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for k in range(1, 30):
        term = term @ scaled / k
        result = result + term
        if np.linalg.norm(term, ord=np.inf) < 1e-18 * np.linalg.norm(result, ord=np.inf):
            break
    for _ in range(s):
        result = result @ result
    return result


def discretise_foh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
    """Exact discretisation of x' = A x + B v with v linear between samples.

    Returns (Phi, G0, G1) so that x[k+1] = Phi x[k] + G0 v[k] + G1 (v[k+1] - v[k]).
    With G1 = 0 this is the zero-order hold. Stable for any stiffness: the
    continuous poles map to exp(lambda dt) inside the unit circle.
    """
    a = np.atleast_2d(np.asarray(a, dtype=float))
    b = np.asarray(b, dtype=float).reshape(a.shape[0], -1)
    nx, nv = b.shape
    big = np.zeros((nx + 2 * nv, nx + 2 * nv))
    big[:nx, :nx] = a * dt
    big[:nx, nx : nx + nv] = b * dt
    big[nx : nx + nv, nx + nv :] = np.eye(nv)
    e = expm(big)
    return e[:nx, :nx], e[:nx, nx : nx + nv], e[:nx, nx + nv :]
