"""Dirichlet learning of A and B from outcomes and posteriors.

Counts accumulate the expected sufficient statistics (lr the learning rate):

    a_m += lr * O_m (x) prod_{f in factors(m)} q(s_f)        (O_m one-hot for an index)
    b_f[:, :, u_f] += lr * q(s_f, t) (x) q(s_f, t-1)

and inference uses E[ln A] = psi(a) - psi(sum_o a) (:meth:`DenseLikelihood.from_dirichlet`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .likelihood import Outcome
from .maths import outcome_vector


def _outer(vectors: Sequence[np.ndarray]) -> np.ndarray:
    out = np.asarray(vectors[0], dtype=np.float64)
    for v in vectors[1:]:
        out = np.multiply.outer(out, v)
    return out


def update_A(
    a: Sequence[np.ndarray],
    obs: Sequence[Outcome],
    qs: Sequence[np.ndarray],
    A_factor_list: Sequence[Sequence[int]] | None = None,
    lr: float = 1.0,
) -> list[np.ndarray]:
    """New counts a_m + lr O_m (x) q(s_factors(m)); the inputs are not modified."""
    out = []
    for m, (a_m, o) in enumerate(zip(a, obs, strict=True)):
        deps = list(range(a_m.ndim - 1)) if A_factor_list is None else A_factor_list[m]
        o_vec = outcome_vector(o, a_m.shape[0])
        out.append(a_m + lr * _outer([o_vec, *[qs[f] for f in deps]]))
    return out


def update_B(
    b: Sequence[np.ndarray],
    qs: Sequence[np.ndarray],
    qs_prev: Sequence[np.ndarray],
    actions: Sequence[int],
    lr: float = 1.0,
) -> list[np.ndarray]:
    """New counts b_f[:, :, u_f] + lr q(s_f, t) (x) q(s_f, t-1); the inputs are not modified."""
    out = []
    for b_f, q, q_prev, u in zip(b, qs, qs_prev, actions, strict=True):
        new = np.array(b_f, dtype=np.float64)
        new[:, :, int(u)] += lr * np.multiply.outer(q, q_prev)
        out.append(new)
    return out
