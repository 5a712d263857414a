"""Expected free energy of fixed policies under a dense likelihood, tabulated once.

G(pi) = sum_t risk + ambiguity (:mod:`.planning`) for Policies used again with the same
:class:`DenseLikelihood`: everything that depends only on the policies and on A (which
prefixes roll out, which combination of factor beliefs each policy predicts from, the
prediction tables) is worked out once, so a call does only the arithmetic:

- roll-out, per factor f and step t: with B~_f[j, u n + i] = B_f[i, j, u] (n states),
  X = Q_(t-1) B~_f holds B_f[:, :, u] q for every distinct prefix q of step t - 1 and every
  action u in one product; the rows of the prefixes of step t are taken from it
  (Q_(-1) = q(s_f), the current posterior);
- prediction, per group of modalities over factors d_1..d_k (all of them in one group
  while the joint table is small), Y[o, c] = sum_s T[o, s] prod_i Q_(d_i)[c_i, s_i] for
  every combination c of distinct rows, T = [A_m of the group; sum_m H[A_m]] side by side
  over the outcome axis (the last row the ambiguity), one factor at a time;
- per case, risk + ambiguity = sum_o Y_o ln Y_o - c . Y_o + Y_H, i.e.
  KL[q(o) || exp C] + E_q(s)[H[P(o | s)]] with c the group's C (its row t when C is per
  step); then G(pi) adds the case of each policy at each step.

The result is the generic path's to rounding (~1e-15); calls with novelty, ``terms``,
transitions given as operators or a likelihood object other than dense A take the
generic path.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import xlogy

if TYPE_CHECKING:
    from .likelihood import DenseLikelihood
    from .planning import Policies

#: Roll out all successors of every prefix at once while that computes at most this many
#: times the rows the policies use (else one product per distinct action).
SUCCESSORS_MAX_RATIO = 4


class _Group:
    """One prediction group: its table, outcome layout and the case of each policy."""

    def __init__(
        self,
        modalities: tuple[int, ...],
        deps: tuple[int, ...],
        T: np.ndarray,
        num_obs: Sequence[int],
        cases: list[np.ndarray | None],
    ):
        self.modalities, self.deps = modalities, deps
        self.n_out = T.shape[0]
        # (n_out * n_(d_1) .. n_(d_k-1), n_(d_k)): the last factor contracts first.
        self.T2 = np.ascontiguousarray(T).reshape(-1, T.shape[-1])
        self.mask = np.ones(self.n_out)
        self.mask[-1] = 0.0  # sum_o Y_o ln Y_o over outcomes, not over the ambiguity row
        self.slices = []
        start = 0
        for m in modalities:
            self.slices.append(slice(start, start + num_obs[m]))
            start += num_obs[m]
        self.cases = cases  # per step: (P,) case of each policy, None when it is the identity

    def weights(self, C: Sequence[np.ndarray], t: int) -> np.ndarray:
        """w = [c, -1] so that w . Y = c . q(o) - E_q(s)[H]."""
        w = np.empty(self.n_out)
        for m, sl in zip(self.modalities, self.slices, strict=True):
            c = C[m]
            w[sl] = c[t] if c.ndim > 1 else c
        w[-1] = -1.0
        return w

    def contract(self, rows: Sequence[np.ndarray]) -> np.ndarray:
        """Y (n_out, K_1 .. K_k) flattened over the cases, c_1 most significant."""
        last = rows[self.deps[-1]]
        X = self.T2.dot(last.T)
        rest = last.shape[0]
        for f in reversed(self.deps[:-1]):
            R = rows[f]
            X = np.matmul(R, X.reshape(-1, R.shape[1], rest))
            rest *= R.shape[0]
        return X.reshape(self.n_out, rest)


class PolicyTables:
    """The policy-only and A-only parts of G for one (likelihood, Policies) pair."""

    def __init__(self, lik: DenseLikelihood, policies: Policies):
        arr = policies.array
        P, T, nf = arr.shape
        self.P, self.T, self.nf = P, T, nf
        self.num_states = lik.num_states
        self.max_action = [int(arr[:, :, f].max()) for f in range(nf)]
        self.usable = bool(arr.min() >= 0)  # negative actions: the generic path's indexing
        # Per factor and step: the action and parent prefix of each distinct prefix, and
        # how many distinct prefixes there are.
        self.prefixes = [[(u, parent) for u, parent, _ in plan] for plan in policies.plan]
        self.counts = [[len(u) for u, _, _ in plan] for plan in policies.plan]
        self._takes: dict[tuple[int, ...], list[list[np.ndarray | None]]] = {}
        self.groups = []
        identity = np.arange(P)
        for mods, deps, Tab in lik._groups():
            cases: list[np.ndarray | None] = []
            for t in range(T):
                flat = policies.plan[deps[0]][t][2]
                for f in deps[1:]:
                    flat = flat * self.counts[f][t] + policies.plan[f][t][2]
                cases.append(None if np.array_equal(flat, identity) else flat)
            self.groups.append(_Group(mods, deps, Tab, lik.num_obs, cases))

    def _gathers(self, num_controls: tuple[int, ...]) -> list[list[np.ndarray | None]]:
        """Per factor and step: the rows of X = Q_(t-1) B~ that the prefixes of step t are
        (index parent * n_u + u), None where they are all of X in order, or an empty array
        where rolling out all successors would cost too much (then one product per
        action)."""
        hit = self._takes.get(num_controls)
        if hit is not None:
            return hit
        out = []
        for f, n_u in enumerate(num_controls):
            steps: list[np.ndarray | None] = []
            previous = 1
            for t, (u, parent) in enumerate(self.prefixes[f]):
                take = parent * n_u + u
                if previous * n_u > SUCCESSORS_MAX_RATIO * len(u) + 8:
                    steps.append(np.empty(0, dtype=np.int64))
                elif t == 0 and np.array_equal(take, np.arange(n_u)):
                    steps.append(None)
                else:
                    steps.append(take)
                previous = len(u)
            out.append(steps)
        self._takes[num_controls] = out
        return out

    def expected_free_energy(
        self, B: Sequence[np.ndarray], C: Sequence[np.ndarray], qs: Sequence[np.ndarray]
    ) -> np.ndarray | None:
        """G (n_policies,), or None when B is not a dense (n, n, n_u) array per factor (the
        generic path then takes the call, and its checks)."""
        nf, T = self.nf, self.T
        if not self.usable or len(B) != nf or len(qs) != nf:
            return None
        flat_B, num_controls = [], []
        for f, n in enumerate(self.num_states):
            Bf = B[f]
            if not isinstance(Bf, np.ndarray) or Bf.ndim != 3 or Bf.shape[:2] != (n, n):
                return None
            if Bf.shape[2] <= self.max_action[f]:
                return None
            if Bf.dtype != np.float64:
                Bf = Bf.astype(np.float64)
            flat_B.append(Bf.transpose(1, 2, 0).reshape(n, -1))
            num_controls.append(Bf.shape[2])
        gathers = self._gathers(tuple(num_controls))
        rows: list[list[np.ndarray]] = [[] for _ in range(T)]
        for f, n in enumerate(self.num_states):
            Q = np.asarray(qs[f], dtype=np.float64)
            for t in range(T):
                take = gathers[f][t]
                if take is not None and take.size == 0:
                    Q = self._by_action(B[f], f, t, Q)
                else:
                    X = Q.dot(flat_B[f]).reshape(-1, n)
                    Q = X if take is None else X.take(take, axis=0)
                rows[t].append(Q)
        C = [np.asarray(c, dtype=np.float64) for c in C]
        fixed = None if any(c.ndim > 1 for c in C) else [g.weights(C, 0) for g in self.groups]
        G = None
        for t in range(T):
            for k, g in enumerate(self.groups):
                Y = g.contract(rows[t])
                w = g.weights(C, t) if fixed is None else fixed[k]
                # sum_o Y_o ln Y_o - c . Y_o + Y_H per case (0 ln 0 = 0).
                score = g.mask.dot(xlogy(Y, Y)) - w.dot(Y)
                case = g.cases[t]
                if case is not None:
                    score = score.take(case)
                if G is None:
                    G = score
                else:
                    G += score
        assert G is not None
        return G

    def _by_action(self, Bf: np.ndarray, f: int, t: int, Q: np.ndarray) -> np.ndarray:
        """Rows B_f[:, :, u_k] q_k of the step's prefixes, one product per distinct action."""
        u, parent = self.prefixes[f][t]
        Q = Q[None] if Q.ndim == 1 else Q
        prev = Q[parent]
        out = np.empty((len(u), Q.shape[1]))
        for action in np.unique(u):
            sel = u == action
            out[sel] = prev[sel].dot(Bf[:, :, action].T)
        return out
