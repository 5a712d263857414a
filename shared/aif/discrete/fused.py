"""Fused parallel fixed-point iteration for dense models with a small joint state space.

Fold every modality's ln P(o_m | s) into one tensor L over all factors; the message to
factor f is then

    m_f = L_(f) . E_f,     E_f = outer product of q_g over g != f (flattened),

L_(f) being L with axis f first, flattened to (n_f, prod_(g != f) n_g), and ln q_f <-
ln D_f + c_f + m_f (c_f the messages of modalities that see f alone, constant). pymdp's
scheme (uniform start, all factors at once, a fixed number of sweeps) then runs on tables
built once per likelihood and outcome:

- the sweeps carry e_f = exp(x_f) unnormalised, s_f = 1 . e_f. The message is multilinear
  in the q_g = e_g / s_g and the outer product of the e_g sums to prod_g s_g, so

      x_f = ln D_f + c_f + m_f = [(L_(f) + (ln D_f + c_f) 1') . E_f] / [1' . E_f]

  with E_f now the outer product of the e_g. Stacking the E_f of all factors into one
  vector E, the table K = [L + x0 S; S] (L block-diagonal, row i of factor f holding
  L_(f)[i] over f's block of columns; S[i, c] = 1 where column c is in that block; x0 =
  ln D + c) gives numerator and denominator of every state in one product, so a sweep is
  z = K . E, x = z_top / z_bottom, e = exp(x), plus gathering E from e (one index and one
  product per further factor; for two factors E_0 = e_1 and E_1 = e_0, a permutation
  folded into K's columns, so none); q_f = e_f / s_f at the end. ln D is folded into K per
  call while K is small; a larger model keeps one block K_f = [L_(f) + c_f 1'; 1'] per
  factor instead (the zeros off the diagonal blocks would cost more than the calls
  saved) and adds ln D at each sweep.
- each ln q_f is first shifted by sigma_f = max_i (c_i + min_j L_(f)[i, j]) (softmax does
  not change): the messages are at least those row minima, so at the maximising i every
  sweep has x_i >= ln max(D_i, EPS), s_f >= EPS, and exp needs no max subtraction (all
  terms are log probabilities, <= 0: only a range over ~700 nats could overflow; that
  case, caught by a non-finite result, reruns normalised and max-shifted at every sweep).

The tables of index outcomes are cached per outcome (outcomes are discrete and recur; the
cache is bounded in bytes); outcomes with categorical vectors build theirs per call.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from .maths import EPS

if TYPE_CHECKING:
    from .likelihood import DenseLikelihood, Outcome, SoftRule

#: Largest joint state space prod_f n_f tabulated (per outcome of each modality).
FUSED_MAX = 1 << 15
#: One block-diagonal table K (2 N x sum_f prod_(g != f) n_g entries), ln D folded into it
#: per call, while K has at most this many entries; one block per factor above.
FOLD_MAX = 1 << 13
#: Bytes of per-outcome tables kept.
CACHE_BYTES = 64 << 20


def index_key(obs: Sequence[Outcome]) -> tuple[int, ...] | None:
    """The outcomes as a tuple of indices, or None if any is a categorical vector."""
    key = []
    for o in obs:
        if not isinstance(o, int | np.integer) and np.ndim(o) != 0:
            return None
        key.append(int(o))
    return tuple(key)


class FusedTables:
    """The block tables of one dense likelihood (module docstring)."""

    def __init__(self, lik: DenseLikelihood):
        sizes = tuple(lik.num_states)
        nf = len(sizes)
        self.sizes, self.nf = sizes, nf
        self.N = N = sum(sizes)
        self.offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        joint = math.prod(sizes)
        self.cols = [joint // n for n in sizes]
        col_off = np.concatenate([[0], np.cumsum(self.cols)[:-1]]).astype(np.int64)
        self.C = sum(self.cols)
        # gathers[k][c]: the state (index into e) of the k-th other factor of column c.
        self.gathers = [np.empty(self.C, dtype=np.int64) for _ in range(nf - 1)]
        self.col_off = col_off
        self.fold = 2 * N * self.C <= FOLD_MAX
        S = np.zeros((N, self.C) if self.fold else (0, 0))
        for f in range(nf):
            others = [g for g in range(nf) if g != f]
            grid = np.indices([sizes[g] for g in others]).reshape(nf - 1, -1)
            cols = slice(col_off[f], col_off[f] + self.cols[f])
            for k, g in enumerate(others):
                self.gathers[k][cols] = self.offsets[g] + grid[k]
            if self.fold:
                S[self.offsets[f] : self.offsets[f] + sizes[f], cols] = 1.0
        self.stacked_gathers = np.stack(self.gathers)  # (nf - 1, C): one take per sweep
        if nf == 2 and self.fold:
            # E = e[gathers[0]] is a permutation of e: fold it into K's columns.
            self.perm: np.ndarray | None = np.argsort(self.gathers[0])
            S = S[:, self.perm]
        else:
            self.perm = None
        self.S = S
        self.e0 = np.concatenate([np.full(n, 1.0 / n) for n in sizes])
        self.blocks = [slice(o, o + n) for o, n in zip(self.offsets, sizes, strict=True)]
        self.ones = np.ones(N)
        same = np.repeat(np.arange(nf), sizes)
        self.blocks_sum = (same[:, None] == same[None, :]).astype(np.float64)
        # Per modality: the constant rows (n_o, N) of one-factor modalities, or ln A
        # transposed to increasing factor order and shaped to broadcast over the joint.
        self.const: list[np.ndarray | None] = []
        self.joint: list[np.ndarray | None] = []
        for m, deps in enumerate(lik.factors):
            LA = lik.log_A[m]
            if len(deps) == 1:
                rows = np.zeros((LA.shape[0], N))
                f = deps[0]
                rows[:, self.offsets[f] : self.offsets[f] + sizes[f]] = LA
                self.const.append(rows)
                self.joint.append(None)
            else:
                self.const.append(None)
                self.joint.append(self._broadcastable(deps, LA, lead=1))
        self._cache: dict[tuple[int, ...], tuple[Any, np.ndarray, np.ndarray, np.ndarray]] = {}
        entry = 8 * ((2 * N if self.fold else 1) * self.C + 3 * N)
        self._cache_max = int(min(1024, max(8, CACHE_BYTES // entry)))

    @classmethod
    def build(cls, lik: DenseLikelihood) -> FusedTables | None:
        """The tables, or None for one factor, a joint state space over FUSED_MAX or
        repeated factors in a modality."""
        sizes = lik.num_states
        if len(sizes) < 2 or math.prod(sizes) > FUSED_MAX:
            return None
        if any(len(set(deps)) != len(deps) for deps in lik.factors):
            return None
        return cls(lik)

    def _broadcastable(self, deps: Sequence[int], L: np.ndarray, lead: int) -> np.ndarray:
        """L over ``deps`` (after ``lead`` leading axes) transposed to increasing factor order
        and reshaped with unit axes for the other factors."""
        order = np.argsort(deps)
        L = np.transpose(L, [*range(lead), *(lead + i for i in order)])
        sorted_deps = [deps[i] for i in order]
        shape = [n if f in sorted_deps else 1 for f, n in enumerate(self.sizes)]
        return np.ascontiguousarray(L).reshape(*L.shape[:lead], *shape)

    def infer(
        self,
        lik: DenseLikelihood,
        obs: Sequence[Outcome],
        prior: Sequence[np.ndarray],
        num_iter: int,
        soft: SoftRule,
    ) -> tuple[list[np.ndarray], Callable[[], float], list[np.ndarray]]:
        """``num_iter`` parallel sweeps from uniform q: (q(s_f) list, accuracy as a function,
        ln max(D_f, EPS) list)."""
        if len(obs) != len(self.const):
            raise ValueError(f"{len(obs)} outcomes for {len(self.const)} modalities")
        if tuple(len(p) for p in prior) != self.sizes:
            raise ValueError(f"priors of {[len(p) for p in prior]} states, not {self.sizes}")
        key = index_key(obs)
        tables, crow, shifted, first = (
            self._outcome(key) if key is not None else self._soft(lik, obs, soft)
        )
        lp = np.log(np.maximum(np.concatenate(prior), EPS))
        if num_iter < 1:
            e = self.e0.copy()
        elif self.fold:
            e = self._sweeps_folded(tables, first, lp, num_iter)
        else:
            e = self._sweeps_blocks(tables, first, lp, num_iter)
        total = self.blocks_sum.dot(e)
        q = e / total
        # A block sum 0 or inf (under- or overflow) leaves NaN in q, and so in its sum.
        if not math.isfinite(q.dot(self.ones)):
            q = self._safe_sweeps(self._L(tables, shifted), lp + shifted, num_iter)
        blocks = self.blocks

        # E_q[ln P(o | s)]: the joint term once (through factor 0) plus the constant rows.
        def acc() -> float:
            n0, c0 = self.sizes[0], self.cols[0]
            L0 = self._L(tables, shifted)[0]
            return float(q[:n0] @ (L0 @ self._others(q)[:c0])) + float(q @ crow)

        return [q[b] for b in blocks], acc, [lp[b] for b in blocks]

    def _sweeps_folded(
        self, Kc: np.ndarray, first: np.ndarray, lp: np.ndarray, num_iter: int
    ) -> np.ndarray:
        """e after ``num_iter`` sweeps through one table K = K_c + [ln D S; 0]; the first
        sweep, from uniform q, is ln D plus its cached messages."""
        N = self.N
        K = Kc.copy()
        K[:N] += lp[:, None] * self.S
        e = np.exp(first + lp)
        z = np.empty(2 * N)
        top, bottom = z[:N], z[N:]
        x = np.empty(N)
        dot, divide, exp, multiply = K.dot, np.divide, np.exp, np.multiply
        rest = num_iter - 1
        if self.perm is not None:
            for _ in range(rest):
                dot(e, z)
                divide(top, bottom, x)
                exp(x, e)
            return e
        stacked = self.stacked_gathers
        E = np.empty(self.C)
        if self.nf == 3:
            for _ in range(rest):
                r = e.take(stacked)
                multiply(r[0], r[1], E)
                dot(E, z)
                divide(top, bottom, x)
                exp(x, e)
            return e
        for _ in range(rest):
            r = e.take(stacked)
            multiply(r[0], r[1], E)
            for k in range(2, self.nf - 1):
                multiply(E, r[k], E)
            dot(E, z)
            divide(top, bottom, x)
            exp(x, e)
        return e

    def _sweeps_blocks(
        self, blocks: list[np.ndarray], first: np.ndarray, lp: np.ndarray, num_iter: int
    ) -> np.ndarray:
        """e after ``num_iter`` sweeps through one block K_f per factor, ln D added; the
        first sweep, from uniform q, is ln D plus its cached messages."""
        N, nf = self.N, self.nf
        e = np.exp(first + lp)
        x = np.empty(N)
        rows = [slice(o, o + n) for o, n in zip(self.offsets, self.sizes, strict=True)]
        xs = [x[r] for r in rows]
        if nf == 2:
            Es = [e[rows[1]], e[rows[0]]]  # views: E_0 = e_1, E_1 = e_0
        else:
            E = np.empty(self.C)
            Es = [E[c : c + k] for c, k in zip(self.col_off, self.cols, strict=True)]
            stacked = self.stacked_gathers
        sizes = self.sizes
        divide, exp, multiply = np.divide, np.exp, np.multiply
        for _ in range(num_iter - 1):
            if nf > 2:
                r = e.take(stacked)
                multiply(r[0], r[1], E)
                for k in range(2, nf - 1):
                    multiply(E, r[k], E)
            for K_f, E_f, x_f, n in zip(blocks, Es, xs, sizes, strict=True):
                z = K_f.dot(E_f)
                divide(z[:n], z[n], x_f)
            x += lp
            exp(x, e)
        return e

    def _others(self, q: np.ndarray) -> np.ndarray:
        """E_f of every factor side by side (columns in the unpermuted order)."""
        E = q.take(self.gathers[0])
        for g in self.gathers[1:]:
            E = E * q.take(g)
        return E

    def _L(self, tables: np.ndarray | list[np.ndarray], shifted: np.ndarray) -> list[np.ndarray]:
        """The blocks L_(f) (n_f, prod_(g != f) n_g) back from the tables."""
        out = []
        for f, n in enumerate(self.sizes):
            rows = slice(self.offsets[f], self.offsets[f] + n)
            if isinstance(tables, list):
                block = tables[f][:n]
            else:
                K = tables if self.perm is None else tables[:, np.argsort(self.perm)]
                block = K[rows, self.col_off[f] : self.col_off[f] + self.cols[f]]
            out.append(block - shifted[rows, None])
        return out

    def _outcome(
        self, key: tuple[int, ...]
    ) -> tuple[np.ndarray | list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        """The tables, c, c - sigma and the first sweep's messages for index outcomes
        ``key``, cached."""
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        crow = np.zeros(self.N)
        J = np.zeros(self.sizes)
        for m, o in enumerate(key):
            const, joint = self.const[m], self.joint[m]
            if const is not None:
                crow = crow + const[o]
            elif joint is not None:
                J = J + joint[o]
        if len(self._cache) >= self._cache_max:
            self._cache.clear()
        self._cache[key] = self._tables(J, crow)
        return self._cache[key]

    def _soft(
        self, lik: DenseLikelihood, obs: Sequence[Outcome], soft: SoftRule
    ) -> tuple[np.ndarray | list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`_outcome` for outcomes with categorical vectors among them (not cached)."""
        crow = np.zeros(self.N)
        J = np.zeros(self.sizes)
        for m, o in enumerate(obs):
            const, joint = self.const[m], self.joint[m]
            if np.ndim(o) == 0:
                row = None if const is None else const[int(o)]
                term = None if joint is None else joint[int(o)]
            elif soft == "expected":
                # O . ln A is linear in the tables.
                o_vec = np.asarray(o, dtype=np.float64)
                row = None if const is None else o_vec @ const
                term = None if joint is None else np.tensordot(o_vec, joint, axes=1)
            else:
                L = lik.log_likelihood(m, o, soft)
                row = None
                if const is not None:
                    row = np.zeros(self.N)
                    f = lik.factors[m][0]
                    row[self.offsets[f] : self.offsets[f] + self.sizes[f]] = L
                term = None if joint is None else self._broadcastable(lik.factors[m], L, 0)
            if row is not None:
                crow = crow + row
            if term is not None:
                J = J + term
        return self._tables(J, crow)

    def _tables(
        self, J: np.ndarray, crow: np.ndarray
    ) -> tuple[np.ndarray | list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        """The tables (K_c, or the blocks K_f), c, c - sigma and the first sweep's messages
        (c - sigma + L . E(uniform q)) from the joint multi-factor term J and the constant
        rows c."""
        N = self.N
        shifted = crow.copy()
        blocks = []
        for f, n in enumerate(self.sizes):
            rows = slice(self.offsets[f], self.offsets[f] + n)
            Lf = np.moveaxis(J, f, 0).reshape(n, -1)
            shifted[rows] -= np.max(crow[rows] + Lf.min(axis=1))
            block = np.concatenate([Lf + shifted[rows, None], np.ones((1, Lf.shape[1]))])
            blocks.append(np.ascontiguousarray(block))  # moveaxis may leave it F-ordered
        # The first sweep's messages, from uniform q (whose outer products sum to 1).
        E0 = self._others(self.e0)
        first = np.concatenate(
            [
                blocks[f][:n] @ E0[self.col_off[f] : self.col_off[f] + self.cols[f]]
                for f, n in enumerate(self.sizes)
            ]
        )
        if not self.fold:
            return blocks, crow, shifted, first
        K = np.zeros((2 * N, self.C))
        for f, n in enumerate(self.sizes):
            rows = slice(self.offsets[f], self.offsets[f] + n)
            cols = slice(self.col_off[f], self.col_off[f] + self.cols[f])
            K[rows, cols] = blocks[f][:n]
            K[N + self.offsets[f] : N + self.offsets[f] + n, cols] = 1.0
        if self.perm is not None:
            K = np.ascontiguousarray(K[:, self.perm])
        return K, crow, shifted, first

    def _safe_sweeps(self, L: list[np.ndarray], x0: np.ndarray, num_iter: int) -> np.ndarray:
        """``num_iter`` updates q <- softmax(x0 + L_(f) . E_f(q)) from uniform q, normalised
        and max-shifted per factor at every sweep."""
        q = self.e0.copy()
        for _ in range(num_iter):
            E = self._others(q)
            m = [Lf @ E[c : c + k] for Lf, c, k in zip(L, self.col_off, self.cols, strict=True)]
            x = x0 + np.concatenate(m)
            x -= np.maximum.reduceat(x, self.offsets).repeat(self.sizes)
            e = np.exp(x)
            q = e / np.add.reduceat(e, self.offsets).repeat(self.sizes)
        return q
