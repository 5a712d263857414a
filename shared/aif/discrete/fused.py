"""Fused parallel fixed-point iteration for dense models with a small joint state space.

Fold every modality's ln P(o_m | s) into one tensor L over all factors (each padded to n
states); then the messages of all factors in one sweep are a single batched product,

    m_f = L_(f) . (outer product of q_g, g != f),     ln q_f <- ln D_f + m_f,

L_(f) being L with axis f first, flattened to (n, n^(nf-1)). The unfolded L_(f) of each
modality and outcome index are tabulated once per likelihood, so a call sums a few tables
and runs the sweeps: pymdp's scheme (uniform start, all factors at once, fixed number of
sweeps) at a fraction of the calls. Padding states get ln q = -inf, so q = 0 there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .likelihood import DenseLikelihood, Outcome, SoftRule

#: Largest padded joint state space n^nf tabulated (per outcome of each modality).
FUSED_MAX = 1 << 15


class FusedTables:
    """Unfolded log-likelihood tables of one dense likelihood."""

    def __init__(self, nf: int, n: int, sizes: tuple[int, ...]):
        self.nf, self.n, self.sizes = nf, n, sizes
        others = [[g for g in range(nf) if g != f] for f in range(nf)]
        self.idx = [np.array([o[k] for o in others]) for k in range(nf - 1)]
        self.const: list[np.ndarray | None] = []  # (n_o, nf, n) rows of one-factor modalities
        self.unfolded: list[np.ndarray | None] = []  # (n_o, nf, n, n^(nf-1)) otherwise
        q0 = np.zeros((nf, n))
        for f, k in enumerate(sizes):
            q0[f, :k] = 1.0 / k
        self.q0 = q0
        self._M: list[np.ndarray | None] | None = None  # two-factor block matrices
        self._cache2: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    @classmethod
    def build(cls, lik: DenseLikelihood) -> FusedTables | None:
        sizes = lik.num_states
        nf, n = len(sizes), max(sizes)
        if nf < 2 or n**nf > FUSED_MAX:
            return None
        tables = cls(nf, n, sizes)
        for m, deps in enumerate(lik.factors):
            rows = [tables.unfold(deps, lik.log_A[m][o]) for o in range(lik.num_obs[m])]
            if len(deps) == 1:
                tables.const.append(np.stack([r[0] for r in rows]))
                tables.unfolded.append(None)
            else:
                tables.const.append(None)
                tables.unfolded.append(np.stack([r[1] for r in rows]))
        return tables

    def unfold(self, deps: Sequence[int], L: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """A term over ``deps`` as a const row (nf, n) (one factor) or L_(f) stack."""
        nf, n = self.nf, self.n
        if len(deps) == 1:
            row = np.zeros((nf, n))
            row[deps[0], : L.size] = L
            return row, None
        order = np.argsort(deps)
        L = np.transpose(L, order)
        sorted_deps = [deps[i] for i in order]
        L = np.pad(L, [(0, n - L.shape[i]) for i in range(L.ndim)])
        full = L.reshape([n if f in sorted_deps else 1 for f in range(nf)])
        full = np.broadcast_to(full, (n,) * nf)
        Lf = np.stack([np.moveaxis(full, f, 0).reshape(n, -1) for f in range(nf)])
        return np.zeros((nf, n)), Lf

    def _term(
        self, lik: DenseLikelihood, m: int, o: Outcome, soft: SoftRule
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        const, unf = self.const[m], self.unfolded[m]
        table = const if const is not None else unf
        assert table is not None
        if np.ndim(o) == 0:
            return (table[int(o)], None) if const is not None else (None, table[int(o)])
        if soft == "expected":
            # O . ln A is linear in the tables.
            x = np.tensordot(np.asarray(o, dtype=np.float64), table, axes=1)
            return (x, None) if const is not None else (None, x)
        row, Lf = self.unfold(lik.factors[m], lik.log_likelihood(m, o, soft))
        return (row, None) if const is not None else (None, Lf)

    def infer(
        self,
        lik: DenseLikelihood,
        obs: Sequence[Outcome],
        log_prior: Sequence[np.ndarray],
        num_iter: int,
        soft: SoftRule,
    ) -> tuple[list[np.ndarray], Callable[[], float]]:
        nf, n = self.nf, self.n
        if nf == 2 and all(np.ndim(o) == 0 for o in obs):
            return self._infer2(obs, log_prior, num_iter)
        x0 = np.full((nf, n), -np.inf)
        for f, lp in enumerate(log_prior):
            x0[f, : lp.size] = lp
        crow = np.zeros((nf, n))  # the one-factor modalities' messages
        Lf = None
        for m, o in enumerate(obs):
            row, unf = self._term(lik, m, o, soft)
            if row is not None:
                crow = crow + row
            if unf is not None:
                Lf = unf if Lf is None else Lf + unf
        if Lf is None:
            Lf = np.zeros((nf, n, n ** (nf - 1)))
        x0 = x0 + crow
        # Shift each row of ln q by a lower bound on its maximum (softmax does not change):
        # the messages are at least the row minima of L_(f), so after the shift every row
        # has an entry >= 0 and exp needs no max subtraction per sweep (all terms are log
        # probabilities, <= 0, so only a range over ~700 nats could overflow: checked).
        x0 = x0 - np.max(x0 + Lf.min(axis=2), axis=1)[:, None]
        q = self._sweeps(x0, Lf, num_iter, shifted=True)
        if not np.all(np.isfinite(q)):
            q = self._sweeps(x0, Lf, num_iter, shifted=False)
        qs = [q[f, :k].copy() for f, k in enumerate(self.sizes)]

        # E_q[ln P(o | s)]: the joint term once (through factor 0) plus the constant rows.
        def acc() -> float:
            return float(q[0] @ (Lf[0] @ self._others(q)[0])) + float(np.sum(q * crow))

        return qs, acc

    def _infer2(
        self, obs: Sequence[Outcome], log_prior: Sequence[np.ndarray], num_iter: int
    ) -> tuple[list[np.ndarray], Callable[[], float]]:
        """Two factors, index outcomes: the messages are linear in q = [q_0; q_1],
        m = M q with M = [[0, L], [L', 0]], tabulated per outcome; one matvec per sweep."""
        n = self.n
        if self._M is None:
            self._M = [None if u is None else _block2(u) for u in self.unfolded]
        x0 = np.full(2 * n, -np.inf)
        x0[: log_prior[0].size] = log_prior[0]
        x0[n : n + log_prior[1].size] = log_prior[1]
        M, crow, row_min = self._outcome2(tuple(int(o) for o in obs))
        x0 = (x0 + crow).reshape(2, n)
        # The row minima of M (zeros included) bound each message from below: see infer.
        x0 = (x0 - np.max(x0 + row_min, axis=1)[:, None]).ravel()
        # x0 rides along as one more column of M against a constant 1 appended to q, and
        # each sweep writes its q into that buffer: four calls per sweep.
        Ma = np.concatenate([M, x0[:, None]], axis=1)
        qa = np.ones(2 * n + 1)
        qa[: 2 * n] = self.q0.ravel()
        q = qa[: 2 * n].reshape(2, n)
        reduce = np.add.reduce
        for _ in range(num_iter):
            e = np.exp(Ma @ qa).reshape(2, n)
            np.divide(e, reduce(e, axis=1)[:, None], out=q)
        q = q.copy()
        qf = q.ravel()
        if not np.all(np.isfinite(qf)):
            Lf = np.stack([M[:n, n:], M[n:, :n]])
            q = self._sweeps(x0.reshape(2, n), Lf, num_iter, shifted=False)
            qf = q.ravel()

        def acc() -> float:
            return 0.5 * float(qf @ (M @ qf)) + float(qf @ crow)

        return [q[0, : self.sizes[0]].copy(), q[1, : self.sizes[1]].copy()], acc

    def _outcome2(self, key: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """M, the constant messages and M's row minima for one outcome, cached (outcomes
        are discrete and recur; the cache is bounded)."""
        hit = self._cache2.get(key)
        if hit is not None:
            return hit
        assert self._M is not None
        n = self.n
        crow = np.zeros(2 * n)
        M = np.zeros((2 * n, 2 * n))
        for m, o in enumerate(key):
            const, Mm = self.const[m], self._M[m]
            if const is not None:
                crow = crow + const[o].ravel()
            elif Mm is not None:
                M = M + Mm[o]
        if len(self._cache2) >= 1024:
            self._cache2.clear()
        self._cache2[key] = (M, crow, M.min(axis=1).reshape(2, n))
        return self._cache2[key]

    def _sweeps(self, x0: np.ndarray, Lf: np.ndarray, num_iter: int, shifted: bool) -> np.ndarray:
        """``num_iter`` parallel updates q <- softmax(x0 + m(q)) from uniform q."""
        q = self.q0
        reduce = np.add.reduce
        for _ in range(num_iter):
            x = x0 + (Lf @ self._others(q)[:, :, None])[:, :, 0]
            if not shifted:
                x = x - x.max(axis=1)[:, None]
            e = np.exp(x)
            q = e / reduce(e, axis=1)[:, None]
        return q

    def _others(self, q: np.ndarray) -> np.ndarray:
        """Row f: the outer product of q_g over g != f, flattened (nf, n^(nf-1))."""
        out = q[self.idx[0]]
        for k in range(1, self.nf - 1):
            out = (out[:, :, None] * q[self.idx[k]][:, None, :]).reshape(self.nf, -1)
        return out


def _block2(unfolded: np.ndarray) -> np.ndarray:
    """Per outcome, M = [[0, L_(0)], [L_(1), 0]] from the (n_o, 2, n, n) unfolded tables."""
    n_o, _, n, _ = unfolded.shape
    M = np.zeros((n_o, 2 * n, 2 * n))
    M[:, :n, n:] = unfolded[:, 0]
    M[:, n:, :n] = unfolded[:, 1]
    return M
