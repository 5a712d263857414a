"""Expected free energy of fixed policies under a dense likelihood, tabulated once.

G(pi) = sum_t risk + ambiguity (:mod:`.planning`) for Policies used again with the same
:class:`DenseLikelihood`: everything that depends only on the policies and on A (which
prefixes roll out, which combination of factor beliefs each policy predicts from, the
prediction tables) is worked out once, so a call does only the arithmetic:

- roll-out, per factor f and step t: with B~_f[j, u n + i] = B_f[i, j, u] (n states),
  X = Q_(t-1) B~_f holds B_f[:, :, u] q for every distinct prefix q of step t - 1 and every
  action u in one product (Q_(-1) = q(s_f), the current posterior); the rows of the
  prefixes of step t are taken from it. B~_f is kept while B_f's contents stay the same;
- prediction, per group of modalities over factors d_1..d_k (all of them in one group
  while the joint table is small), Y[o, c] = sum_s T[o, s] prod_i Q_(d_i)[c_i, s_i] for
  every combination c of distinct rows, T = [A_m of the group; sum_m H[A_m]] side by side
  over the outcome axis (the last row the ambiguity): one product with the joint beliefs
  prod_i Q_(d_i)[c_i, s_i] while they are few, else one factor at a time;
- per case, risk + ambiguity = sum_o Y_o ln Y_o - c . Y_o + Y_H, i.e.
  KL[q(o) || exp C] + E_q(s)[H[P(o | s)]] with c the group's C (its row t when C is per
  step); then G(pi) adds the case of each policy at each step (for several steps, all
  steps' cases scored at once and summed per policy by one product with an incidence
  matrix).

The result is the generic path's to rounding (~1e-15); calls with novelty, ``terms``,
transitions given as operators or a likelihood object other than dense A take the
generic path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import xlogy

from .maths import EPS

if TYPE_CHECKING:
    from .likelihood import DenseLikelihood
    from .planning import Policies

_F64 = np.dtype(np.float64)

#: Policies of several steps score every step's cases at once and sum them per policy with
#: one product by a (policies x cases) incidence matrix while it has at most this many
#: entries (else per step, gathered and added).
INCIDENCE_MAX = 1 << 16

#: A group over several factors predicts from the joint beliefs of its cases (one product)
#: while they have at most this many entries (cases x joint states); else factor by factor.
JOINT_BELIEFS_MAX = 1 << 14

#: Roll out all successors of every prefix at once while that computes at most this many
#: times the rows the policies use (else one product per distinct action).
SUCCESSORS_MAX_RATIO = 4


def _ylogy(Y: np.ndarray) -> np.ndarray:
    """Y ln Y elementwise (0 ln 0 = 0): xlogy for small arrays, the vectorised ln of
    max(Y, EPS) times Y for larger ones (faster per entry, the same to 1e-14)."""
    if Y.size <= 512:
        return xlogy(Y, Y)
    return Y * np.log(np.maximum(Y, EPS))


class _Group:
    """One prediction group: its tables, outcome layout and the case of each policy."""

    def __init__(
        self,
        modalities: tuple[int, ...],
        deps: tuple[int, ...],
        T: np.ndarray,
        num_obs: Sequence[int],
        cases: list[np.ndarray | None],
        case_counts: list[list[int]],
    ):
        self.modalities, self.deps = modalities, deps
        self.n_out = T.shape[0]
        T = np.ascontiguousarray(T)
        # (n_out, prod n_(d_i)) for one product with the joint beliefs; (n_out * n_(d_1) ..
        # n_(d_k-1), n_(d_k)) for the factor-by-factor contraction (the last factor first).
        self.T_joint = T.reshape(self.n_out, -1)
        self.T_last = T.reshape(-1, T.shape[-1])
        self.ones = np.ones(self.n_out)
        self.mask = np.ones(self.n_out)
        self.mask[-1] = 0.0  # sum_o Y_o ln Y_o over outcomes, not over the ambiguity row
        self.slices = []
        start = 0
        for m in modalities:
            self.slices.append(slice(start, start + num_obs[m]))
            start += num_obs[m]
        self.cases = cases  # per step: (P,) case of each policy, None when it is the identity
        self.case_counts = case_counts  # per step: the distinct rows of each factor in deps
        joint_states = self.T_joint.shape[1]
        self.joint = [
            len(deps) > 1 and math.prod(counts) * joint_states <= JOINT_BELIEFS_MAX
            for counts in case_counts
        ]
        self.incidence: np.ndarray | None = None  # (P, sum_t cases_t) for several steps
        # One step over two factors: T with d_1's axis first, (n_(d_1), n_out n_(d_2)), so
        # both contractions are plain products and Y comes as (K_1 n_out, K_2); then
        # M[c_1, c_1 n_out + o] = mask_o sums over the outcomes per case.
        self.pair: np.ndarray | None = None
        self.pair_mask: np.ndarray | None = None
        if len(deps) == 2:
            self.pair = np.ascontiguousarray(T.transpose(1, 0, 2)).reshape(T.shape[1], -1)
            if len(case_counts) == 1:
                self.pair_mask = np.kron(np.eye(case_counts[0][0]), self.mask[None, :])

    def predict(self, rows: Sequence[np.ndarray], t: int) -> np.ndarray:
        """Y (n_out, K_1 .. K_k) over the cases of step t, flattened, c_1 most significant."""
        deps = self.deps
        if len(deps) == 1:
            return self.T_joint.dot(rows[deps[0]].T)
        if self.pair is not None:
            R1, R2 = rows[deps[0]], rows[deps[1]]
            Y = R1.dot(self.pair).reshape(-1, R2.shape[1]).dot(R2.T)  # (K_1 n_out, K_2)
            k1, k2 = R1.shape[0], R2.shape[0]
            return Y.reshape(k1, self.n_out, k2).transpose(1, 0, 2).reshape(self.n_out, k1 * k2)
        if self.joint[t]:
            Q = rows[deps[0]]
            for f in deps[1:]:
                R = rows[f]
                Q = (Q[:, None, :, None] * R[None, :, None, :]).reshape(
                    Q.shape[0] * R.shape[0], Q.shape[1] * R.shape[1]
                )
            return self.T_joint.dot(Q.T)
        last = rows[deps[-1]]
        X = self.T_last.dot(last.T)
        rest = last.shape[0]
        for f in reversed(deps[:-1]):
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
        # (key, value) pairs, each replaced whole (a call reads one pair, so concurrent
        # calls with other B or C never mix a key with another's value): C's weights, and
        # per factor B~_f with the (shape, bytes) of the B_f it was made from.
        self._weights_entry: tuple[tuple, list[tuple[list[np.ndarray], np.ndarray]]] | None = None
        self._flat_entry: list[tuple[tuple, np.ndarray] | None] = [None] * nf
        self.groups = []
        identity = np.arange(P)
        for mods, deps, Tab in lik._groups():
            cases: list[np.ndarray | None] = []
            flats, counts = [], []
            for t in range(T):
                flat = policies.plan[deps[0]][t][2]
                for f in deps[1:]:
                    flat = flat * self.counts[f][t] + policies.plan[f][t][2]
                cases.append(None if np.array_equal(flat, identity) else flat)
                flats.append(flat)
                counts.append([self.counts[f][t] for f in deps])
            group = _Group(mods, deps, Tab, lik.num_obs, cases, counts)
            sizes = [math.prod(c) for c in counts]
            if T > 1 and P * sum(sizes) <= INCIDENCE_MAX:
                group.incidence = np.zeros((P, sum(sizes)))
                start = 0
                for flat, size in zip(flats, sizes, strict=True):
                    group.incidence[identity, start + flat] = 1.0
                    start += size
            self.groups.append(group)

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
            for u, parent in self.prefixes[f]:
                take = parent * n_u + u
                if previous * n_u > SUCCESSORS_MAX_RATIO * len(u) + 8:
                    steps.append(np.empty(0, dtype=np.int64))
                elif np.array_equal(take, np.arange(previous * n_u)):
                    steps.append(None)
                else:
                    steps.append(take)
                previous = len(u)
            out.append(steps)
        self._takes[num_controls] = out
        return out

    def _transitions(self, B: Sequence[np.ndarray]) -> tuple[list[np.ndarray], tuple] | None:
        """(B~_f per factor, the numbers of actions), or None unless every B_f is a dense
        (n, n, n_u) array with enough actions for the policies."""
        if len(B) != self.nf:
            return None
        flats, num_controls = [], []
        for f, n in enumerate(self.num_states):
            Bf = B[f]
            if type(Bf) is not np.ndarray or Bf.ndim != 3:
                return None
            if Bf.dtype is not _F64:
                Bf = Bf.astype(np.float64)
            shape = Bf.shape
            if shape[0] != n or shape[1] != n or shape[2] <= self.max_action[f]:
                return None
            key = (shape, Bf.tobytes())
            entry = self._flat_entry[f]
            if entry is None or entry[0] != key:
                entry = (key, Bf.transpose(1, 2, 0).reshape(n, -1))  # B~[j, u n + i]
                self._flat_entry[f] = entry
            flats.append(entry[1])
            num_controls.append(shape[2])
        return flats, tuple(num_controls)

    def expected_free_energy(
        self, B: Sequence[np.ndarray], C: Sequence[np.ndarray], qs: Sequence[np.ndarray]
    ) -> np.ndarray | None:
        """G (n_policies,), or None when B is not a dense (n, n, n_u) array per factor (the
        generic path then takes the call, and its checks)."""
        T = self.T
        if not self.usable or len(qs) != self.nf:
            return None
        transitions = self._transitions(B)
        if transitions is None:
            return None
        flats, num_controls = transitions
        gathers = self._gathers(num_controls)
        rows: list[list[np.ndarray]] = [[] for _ in range(T)]
        for f, n in enumerate(self.num_states):
            flat, steps = flats[f], gathers[f]
            Q = np.asarray(qs[f], dtype=np.float64)
            for t in range(T):
                take = steps[t]
                if take is not None and take.size == 0:
                    Q = self._by_action(flat, n, f, t, Q)
                else:
                    X = Q.dot(flat).reshape(-1, n)
                    Q = X if take is None else X.take(take, axis=0)
                rows[t].append(Q)
        G = None
        for g, (per_step, stacked) in zip(self.groups, self._weights(C), strict=True):
            if T == 1:
                if g.pair_mask is not None:
                    R1, R2 = rows[0][g.deps[0]], rows[0][g.deps[1]]
                    Y = R1.dot(g.pair).reshape(-1, R2.shape[1]).dot(R2.T)
                    part = (g.pair_mask.dot(_ylogy(Y)) - stacked.dot(Y)).reshape(-1)
                else:
                    Y = g.predict(rows[0], 0)
                    # sum_o Y_o ln Y_o - c . Y_o + Y_H per case (0 ln 0 = 0).
                    part = g.mask.dot(_ylogy(Y)) - stacked.dot(Y)
                if g.cases[0] is not None:
                    part = part.take(g.cases[0])
            elif g.incidence is not None:
                # Every step's cases side by side, scored at once, summed per policy.
                if len(g.deps) == 1:
                    f = g.deps[0]
                    Y = g.T_joint.dot(np.concatenate([rows[t][f] for t in range(T)]).T)
                else:
                    Y = np.concatenate([g.predict(rows[t], t) for t in range(T)], axis=1)
                if stacked.ndim == 1:
                    score = g.mask.dot(_ylogy(Y)) - stacked.dot(Y)
                else:
                    score = g.mask.dot(_ylogy(Y)) - g.ones.dot(stacked * Y)
                part = g.incidence.dot(score)
            else:
                part = None
                for t in range(T):
                    Y = g.predict(rows[t], t)
                    score = g.mask.dot(_ylogy(Y)) - per_step[t].dot(Y)
                    case = g.cases[t]
                    if case is not None:
                        score = score.take(case)
                    if part is None:
                        part = score
                    else:
                        part += score
            if G is None:
                G = part
            else:
                G += part
        return G

    def _weights(self, C: Sequence[np.ndarray]) -> list[tuple[list[np.ndarray], np.ndarray]]:
        """Per group: w_t = [c_t, -1] per step (so that w_t . Y = c_t . q(o) - E_q(s)[H])
        and, for scoring at once, w itself when C has no steps, else the w_t as columns
        repeated over each step's cases; kept while C's contents stay the same
        (preferences seldom change between calls)."""
        C = [np.asarray(c, dtype=np.float64) for c in C]
        key = tuple((c.shape, c.tobytes()) for c in C)
        entry = self._weights_entry
        if entry is not None and entry[0] == key:
            return entry[1]
        per_step_C = any(c.ndim > 1 for c in C)
        out = []
        for g in self.groups:
            steps = []
            for t in range(self.T):
                w = np.empty(g.n_out)
                for m, sl in zip(g.modalities, g.slices, strict=True):
                    w[sl] = C[m][t] if C[m].ndim > 1 else C[m]
                w[-1] = -1.0
                steps.append(w)
            stacked = steps[0]
            if g.pair_mask is not None:
                stacked = np.kron(np.eye(g.pair_mask.shape[0]), steps[0][None, :])
            if g.incidence is not None and per_step_C:
                sizes = [math.prod(c) for c in g.case_counts]
                stacked = np.repeat(np.stack(steps, axis=1), sizes, axis=1)
            out.append((steps, stacked))
        self._weights_entry = (key, out)
        return out

    def _by_action(self, flat: np.ndarray, n: int, f: int, t: int, Q: np.ndarray) -> np.ndarray:
        """Rows B_f[:, :, u_k] q_k of the step's prefixes, one product per distinct action
        (B_f[:, :, u]' = B~[:, u n : (u + 1) n])."""
        u, parent = self.prefixes[f][t]
        Q = Q[None] if Q.ndim == 1 else Q
        prev = Q[parent]
        out = np.empty((len(u), n))
        for action in np.unique(u):
            sel = u == action
            out[sel] = prev[sel].dot(flat[:, action * n : (action + 1) * n])
        return out
