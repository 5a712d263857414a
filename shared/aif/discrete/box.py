"""A structured likelihood: a target on a grid seen through a box around the fixation.

Factors: 0 = target cell t, 1 = fixation cell l (both on an H x W grid, row-major), 2 =
acuity k (K levels). Modalities: 0 = *where* (the fixation cell itself, exact), 1 = *what*
(n_c classes) with

    P(what | t, l, k) = R[k, 1, what] if t lies in box_k(l) else R[k, 0, what],

box_k(l) = rows l_r + lo_k .. l_r + hi_k and the same columns (clipped at the edges), R the
recognition confusion at each acuity. This is level 2's saccade model: a dense A would be
n_c x (HW)^2 x K; here every message and prediction is a box sum of an integral image,
O(K HW) per distinct belief. :meth:`to_dense` gives the dense A (small grids) for tests.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .likelihood import Outcome, Prediction, SoftRule
from .maths import EPS, entropy_xlogx, log_stable, outcome_vector


class BoxLikelihood:
    """P(where, what | t, l, k) for a target seen through per-acuity boxes (see module)."""

    def __init__(
        self, shape: tuple[int, int], extents: Sequence[tuple[int, int]], R: np.ndarray
    ) -> None:
        self.H, self.W = shape
        n = self.H * self.W
        self.R = np.asarray(R, dtype=np.float64)  # (K, 2, n_c): outside, inside
        K = len(extents)
        if self.R.shape[:2] != (K, 2):
            raise ValueError(f"R of shape {self.R.shape}, expected ({K}, 2, n_c)")
        self.num_states = (n, n, K)
        self.num_obs = (n, self.R.shape[2])
        self.factors = [(1,), (0, 1, 2)]
        self.HR = entropy_xlogx(self.R, axis=2)  # (K, 2) H[P(what | out/in, k)]
        self._box = self._corners(extents)  # sums of a target map over box_k(l), per l
        self._spread = self._corners([(-hi, -lo) for lo, hi in extents])  # l's whose box has t

    def _corners(self, extents: Sequence[tuple[int, int]]) -> tuple[np.ndarray, ...]:
        """Flat integral-image indices (K, HW) of the four corners of each box."""
        r, c = np.divmod(np.arange(self.H * self.W), self.W)
        lo = np.array([e[0] for e in extents])[:, None]
        hi = np.array([e[1] for e in extents])[:, None]
        r0, r1 = np.clip(r + lo, 0, self.H), np.clip(r + hi + 1, 0, self.H)
        c0, c1 = np.clip(c + lo, 0, self.W), np.clip(c + hi + 1, 0, self.W)
        # Empty boxes (clipped away) give r1 <= r0: zero sum.
        r1, c1 = np.maximum(r1, r0), np.maximum(c1, c0)
        w = self.W + 1
        return r1 * w + c1, r0 * w + c1, r1 * w + c0, r0 * w + c0

    def _sums(self, maps: np.ndarray, corners: tuple[np.ndarray, ...]) -> np.ndarray:
        """Box sums (B, K, HW) of B maps over the grid (B, HW), via integral images."""
        B = maps.shape[0]
        ii = np.zeros((B, self.H + 1, self.W + 1))
        ii[:, 1:, 1:] = maps.reshape(B, self.H, self.W).cumsum(axis=1).cumsum(axis=2)
        ii = ii.reshape(B, -1)
        a, b, c, d = corners
        return ii[:, a] - ii[:, b] - ii[:, c] + ii[:, d]

    def _what_values(self, o: Outcome, soft: SoftRule) -> np.ndarray:
        """v[k, b] = ln P(what = o | outside (b=0) / inside (b=1), k)."""
        if np.ndim(o) == 0:
            return log_stable(self.R[:, :, int(o)])
        o_vec = outcome_vector(o, self.num_obs[1])
        if soft == "expected":
            return log_stable(self.R) @ o_vec
        return log_stable(self.R @ o_vec)

    def _where_values(self, o: Outcome, soft: SoftRule) -> np.ndarray:
        """ln P(where = o | l) for the identity likelihood of the fixation."""
        o_vec = outcome_vector(o, self.num_obs[0])
        if np.ndim(o) == 0 or soft == "marginal":
            return log_stable(o_vec)
        return (1.0 - o_vec) * np.log(EPS)

    def evidence(self, obs: Sequence[Outcome], soft: SoftRule = "marginal") -> _BoxEvidence:
        return _BoxEvidence(self, self._where_values(obs[0], soft), self._what_values(obs[1], soft))

    def predict(
        self, qs: Sequence[np.ndarray], index: Sequence[np.ndarray] | None = None
    ) -> list[Prediction]:
        if index is None:
            index = [np.arange(qs[0].shape[0])] * 3
        qt, ql, qk = qs
        # p_in[a, k, b] = sum_l ql[b, l] sum_{t in box_k(l)} qt[a, t]
        p_in = np.einsum("akl,bl->abk", self._sums(qt, self._box), ql)
        d_R = self.R[:, 1] - self.R[:, 0]  # (K, n_c)
        qo = np.einsum("abk,ck,ko->abco", p_in, qk, d_R) + (qk @ self.R[:, 0])[None, None]
        amb = np.einsum("abk,ck,k->abc", p_in, qk, self.HR[:, 1] - self.HR[:, 0])
        amb = amb + (qk @ self.HR[:, 0])[None, None]
        K1, K2 = ql.shape[0], qk.shape[0]
        flat = (index[0] * K1 + index[1]) * K2 + index[2]
        where = Prediction(ql, np.zeros(ql.shape[0]), index[1], (0,))
        what = Prediction(qo.reshape(-1, qo.shape[-1]), amb.reshape(-1), flat, (1,))
        return [where, what]

    def to_dense(self) -> list[np.ndarray]:
        """The dense A: where (HW, HW) over l, what (n_c, HW, HW, K) over (t, l, k)."""
        n, K = self.num_states[0], self.num_states[2]
        eye = np.eye(n)
        inside = self._sums(eye, self._box).transpose(0, 2, 1) > 0.5  # (t, l, k)
        what = np.where(
            inside[None], self.R[:, 1].T[:, None, None, :], self.R[:, 0].T[:, None, None, :]
        )
        assert what.shape == (self.num_obs[1], n, n, K)
        return [eye, what]


class _BoxEvidence:
    """Messages of one (where, what) outcome, by box sums of the current marginals."""

    def __init__(self, lik: BoxLikelihood, where: np.ndarray, v: np.ndarray):
        self.lik, self.where, self.v0, self.dv = lik, where, v[:, 0], v[:, 1] - v[:, 0]

    def messages(self, qs: Sequence[np.ndarray]) -> list[np.ndarray]:
        qt, ql, qk = qs
        lik = self.lik
        S = lik._sums(qt[None], lik._box)[0]  # (K, HW) target mass in box_k(l)
        spread = lik._sums(ql[None], lik._spread)[0]  # (K, HW) fixation mass seeing t
        w = qk * self.dv
        m_t = float(qk @ self.v0) + w @ spread
        m_l = float(qk @ self.v0) + w @ S + self.where
        m_k = self.v0 + self.dv * (S @ ql)
        return [m_t, m_l, m_k]

    def accuracy(self, qs: Sequence[np.ndarray]) -> float:
        qt, ql, qk = qs
        S = self.lik._sums(qt[None], self.lik._box)[0]
        return float(qk @ (self.v0 + self.dv * (S @ ql)) + ql @ self.where)
