"""Small numerical helpers shared by the discrete engine (float64 throughout)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.special import digamma

#: Floor under probabilities before a logarithm: ln max(p, EPS). The same floor as pymdp's,
#: so models with exact zeros agree with it too.
EPS = float(np.finfo(np.float64).eps)


def log_stable(x: np.ndarray) -> np.ndarray:
    """ln max(x, EPS), elementwise."""
    return np.log(np.maximum(x, EPS))


def softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """softmax(x) = exp(x - max x) / sum exp(x - max x) along ``axis``."""
    if x.ndim == 1:
        # The hot path (state inference, q(pi)): a short vector's max from Python floats,
        # the sum as a dot with ones (both cheaper than a ufunc reduction).
        n = x.shape[0]
        top = max(x.tolist()) if n <= 16 else np.maximum.reduce(x)
        e = np.exp(x - top)
        e /= e.dot(_ones(n))
        return e
    e = np.exp(x - np.max(x, axis=axis, keepdims=True))
    return e / np.sum(e, axis=axis, keepdims=True)


_ONES: dict[int, np.ndarray] = {}


def _ones(n: int) -> np.ndarray:
    """A read-only vector of n ones, kept per length."""
    v = _ONES.get(n)
    if v is None:
        if len(_ONES) > 256:
            _ONES.clear()
        v = _ONES[n] = np.ones(n)
        v.flags.writeable = False
    return v


def log_softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """ln softmax(x) along ``axis``."""
    z = x - np.max(x, axis=axis, keepdims=True)
    return z - np.log(np.sum(np.exp(z), axis=axis, keepdims=True))


def normalise_C(C: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Log preferences as SPM keeps them: C_m <- ln softmax(C_m), so exp(C_m) is a distribution.

    A C of shape (horizon, n_o) holds one preference per policy step (normalised per step).
    """
    return [log_softmax(np.asarray(c, dtype=np.float64), axis=-1) for c in C]


def entropy_xlogx(p: np.ndarray, axis: int = 0) -> np.ndarray:
    """H[p] = -sum p ln p along ``axis`` (0 ln 0 = 0)."""
    return -np.sum(p * log_stable(p), axis=axis)


def dirichlet_mean(a: np.ndarray) -> np.ndarray:
    """E[A] = a / sum_o a for Dirichlet counts a over the outcome axis 0."""
    return a / np.sum(a, axis=0, keepdims=True)


def dirichlet_log_mean(a: np.ndarray) -> np.ndarray:
    """E[ln A] = psi(a) - psi(sum_o a) for Dirichlet counts a over the outcome axis 0."""
    a = np.maximum(a, EPS)
    return digamma(a) - digamma(np.sum(a, axis=0, keepdims=True))


def novelty_weights(a: np.ndarray) -> np.ndarray:
    """W = ln(sum a) - ln a + psi(a + 1) - psi(sum a + 1), masked to a > 0.

    The expected information gain about A from one more outcome o in state s is
    sum_o q(o | s) W[o, s] (the exact form, Da Costa et al. 2020 eq. D.15, which is what
    pymdp 1.x uses; for large counts W ~ 1/(2a) - 1/(2 sum a), SPM's approximation).
    """
    safe = np.maximum(a, EPS)
    total = np.sum(safe, axis=0, keepdims=True)
    w = np.log(total) - np.log(safe) + digamma(safe + 1.0) - digamma(total + 1.0)
    return w * (a > 0)


def outcome_vector(o: int | np.ndarray, n: int) -> np.ndarray:
    """An outcome as a categorical vector: one-hot for an index, the vector itself if soft."""
    if np.ndim(o) == 0:
        v = np.zeros(n)
        v[int(o)] = 1.0
        return v
    v = np.asarray(o, dtype=np.float64)
    if v.shape != (n,):
        raise ValueError(f"soft outcome of shape {v.shape}, expected ({n},)")
    return v


def contract_except(T: np.ndarray, qs: Sequence[np.ndarray], keep: int) -> np.ndarray:
    """sum over every axis of T except ``keep`` of T * prod_i q_i (q_i along axis i).

    Axes after ``keep`` go first as matrix-vector products on the last axis, then the axes
    before it on the first axis: only plain matmuls, no einsum path search per call.
    """
    if T.ndim == 2:
        return T @ qs[1] if keep == 0 else qs[0] @ T
    out = T
    for ax in range(T.ndim - 1, keep, -1):
        out = out @ qs[ax]
    for ax in range(keep):
        out = qs[ax] @ out.reshape(out.shape[0], -1)
        out = out.reshape(T.shape[ax + 1 : keep + 1])
    return out
