"""Likelihoods P(o | s): the protocol inference and EFE use, and its dense implementation.

Inference and expected free energy never index A themselves: they ask a likelihood object

- ``evidence(obs)`` -> an :class:`Evidence` for one outcome per modality, whose
  ``messages(qs)`` are the mean-field log-likelihood messages per factor f,
  sum_m E_{q(s\\f)}[ln P(o_m | s)], and whose ``accuracy(qs)`` is E_q(s)[ln P(o | s)];
- ``predict(rows, index)`` -> :class:`Prediction` tables: the predicted outcomes
  q(o_m) = sum_s P(o_m | s) prod_f q(s_f) and the ambiguity E_q(s)[H[P(o_m | s)]] for
  every distinct combination of predicted factor beliefs at one policy step (``rows[f]``
  the distinct q(s_f | pi), ``index[f]`` which one each policy has), with the gather
  that maps them back to policies;

so a model too big for a dense A (level 2: 512 x 512 x 5 states) supplies these from its
structure (box sums, :mod:`.box`), and :class:`DenseLikelihood` is the reference for
small models (and the fast path for them: see :mod:`.fused`).

Soft outcomes: an outcome O (a categorical vector) enters as ln(O . A), the log probability
of the evidence O under each state (SPM's convention, exact Bayes for a recognised class
distribution): ``soft="marginal"``, the default. pymdp 1.x uses the expected log
likelihood O . ln A instead: ``soft="expected"``. Both equal ln A[o] for a one-hot O.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal, NamedTuple, Protocol

import numpy as np

from .fused import FusedTables, index_key
from .maths import (
    EPS,
    contract_except,
    dirichlet_log_mean,
    dirichlet_mean,
    entropy_xlogx,
    log_stable,
    outcome_vector,
    softmax,
)

Outcome = int | np.ndarray
SoftRule = Literal["marginal", "expected"]

#: Fold all log-likelihood tensors into one over the joint state space when it is at most
#: this big: one contraction per factor per iteration instead of one per modality.
JOINT_MAX = 1 << 18


class Prediction(NamedTuple):
    """Predictions of some modalities: ``qo[index[p]]`` and ``ambiguity[index[p]]`` for row p.

    ``qo`` holds q(o_m) of the listed ``modalities`` side by side along its last axis, and
    ``ambiguity`` their summed E_q(s)[H[P(o_m | s)]] (both add over modalities in G).
    """

    qo: np.ndarray  # (K, sum of n_o) for each distinct case
    ambiguity: np.ndarray  # (K,)
    index: np.ndarray  # (P,) the case of each row
    modalities: tuple[int, ...]


class Evidence(Protocol):
    """The outcome of one time step, bound to a likelihood."""

    def messages(self, qs: Sequence[np.ndarray]) -> list[np.ndarray]:
        """ln-likelihood message per factor f: sum_m E_{q(s\\f)}[ln P(o_m | s)], shape (n_f,)."""
        ...

    def accuracy(self, qs: Sequence[np.ndarray]) -> float:
        """E_q(s)[ln P(o | s)] under the mean-field q(s) = prod_f q(s_f)."""
        ...


class Likelihood(Protocol):
    """What inference and expected free energy need from P(o | s)."""

    num_states: tuple[int, ...]
    num_obs: tuple[int, ...]

    def evidence(self, obs: Sequence[Outcome], soft: SoftRule = "marginal") -> Evidence:
        """Bind outcomes (an index or a categorical vector per modality)."""
        ...

    def predict(
        self, qs: Sequence[np.ndarray], index: Sequence[np.ndarray] | None = None
    ) -> list[Prediction]:
        """Per modality, q(o_m) and E_q(s)[H[P(o_m | s)]] for P joint beliefs.

        qs[f] (K_f, n_f) holds the distinct beliefs about factor f and ``index[f]`` (P,)
        which of them each of the P rows uses (None: K_f = P, row p uses qs[f][p]), so
        work scales with the distinct beliefs, not with the policies; each
        :class:`Prediction` is returned as a table over distinct cases plus its gather.
        """
        ...


class _DenseEvidence:
    """Log-likelihood tensors of one outcome: constants per factor plus multi-factor terms."""

    def __init__(
        self, num_states: tuple[int, ...], terms: list[tuple[tuple[int, ...], np.ndarray]]
    ):
        self.num_states = num_states
        self.const = [np.zeros(n) for n in num_states]
        multi: dict[tuple[int, ...], np.ndarray] = {}
        for deps, L in terms:
            # Axes in increasing factor order, so terms over the same factors add up.
            order = np.argsort(deps)
            deps, L = tuple(deps[i] for i in order), np.transpose(L, order)
            if len(deps) == 1:
                # A modality that sees one factor sends the same message at every iteration.
                self.const[deps[0]] = self.const[deps[0]] + L
            else:
                multi[deps] = multi[deps] + L if deps in multi else L
        if len(multi) > 1:
            union = tuple(sorted({f for deps in multi for f in deps}))
            if int(np.prod([num_states[f] for f in union])) <= JOINT_MAX:
                joint = np.zeros([num_states[f] for f in union])
                for deps, L in multi.items():
                    shape = [num_states[f] if f in deps else 1 for f in union]
                    joint = joint + L.reshape(shape)
                multi = {union: joint}
        self.multi = list(multi.items())

    def messages(self, qs: Sequence[np.ndarray]) -> list[np.ndarray]:
        out = list(self.const)
        for deps, L in self.multi:
            for f, msg in zip(deps, _all_messages(L, [qs[f] for f in deps]), strict=True):
                out[f] = out[f] + msg
        return out

    def accuracy(self, qs: Sequence[np.ndarray]) -> float:
        acc = sum(float(c @ q) for c, q in zip(self.const, qs, strict=True))
        for deps, L in self.multi:
            local = [qs[f] for f in deps]
            acc += float(contract_except(L, local, 0) @ local[0])
        return acc


class DenseLikelihood:
    """P(o_m | s) as dense arrays A[m] of shape [n_o, n_s(f) for f in A_factor_list[m]].

    ``log_A`` replaces ln A in inference (E[ln A] = psi(a) - psi(sum a) when learning, see
    :meth:`from_dirichlet`); predictions and ambiguity use A itself (the mean when learning).
    """

    def __init__(
        self,
        A: Sequence[np.ndarray],
        A_factor_list: Sequence[Sequence[int]] | None = None,
        num_states: Sequence[int] | None = None,
        log_A: Sequence[np.ndarray] | None = None,
    ):
        self.A = [np.asarray(a, dtype=np.float64) for a in A]
        if A_factor_list is None:
            A_factor_list = [list(range(a.ndim - 1)) for a in self.A]
        self.factors = [tuple(int(f) for f in deps) for deps in A_factor_list]
        sizes: dict[int, int] = {}
        for a, deps in zip(self.A, self.factors, strict=True):
            if a.ndim != len(deps) + 1:
                raise ValueError(f"A of shape {a.shape} does not match factors {deps}")
            for f, n in zip(deps, a.shape[1:], strict=True):
                if sizes.setdefault(f, n) != n:
                    raise ValueError(f"factor {f} has {sizes[f]} and {n} states in A")
        if num_states is None:
            num_states = [sizes[f] for f in range(max(sizes) + 1)]
        self.num_states = tuple(int(n) for n in num_states)
        self.num_obs = tuple(a.shape[0] for a in self.A)
        self.log_A = (
            [log_stable(a) for a in self.A]
            if log_A is None
            else [np.asarray(x, dtype=np.float64) for x in log_A]
        )
        # H[P(o | s)] per state configuration, for the ambiguity term.
        self.H = [entropy_xlogx(a, axis=0) for a in self.A]
        self._stacked: list[tuple[tuple[int, ...], tuple[int, ...], np.ndarray]] | None = None
        self._fused: FusedTables | bool | None = None
        # One factor: L and exp(L) per outcome.
        self._rows: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray]] = {}
        # Tables pay off on reuse: build them from a second call on (see fused_infer).
        self._inferences = 0
        self._predictions = 0

    @classmethod
    def from_dirichlet(
        cls,
        a: Sequence[np.ndarray],
        A_factor_list: Sequence[Sequence[int]] | None = None,
        num_states: Sequence[int] | None = None,
    ) -> DenseLikelihood:
        """A = E[A] = a / sum a for prediction, E[ln A] = psi(a) - psi(sum a) for inference."""
        return cls(
            [dirichlet_mean(x) for x in a],
            A_factor_list,
            num_states,
            log_A=[dirichlet_log_mean(x) for x in a],
        )

    def log_likelihood(self, m: int, o: Outcome, soft: SoftRule = "marginal") -> np.ndarray:
        """ln P(o_m | s) over modality m's factors: ln A[o] for an index, else the soft rule."""
        if np.ndim(o) == 0:
            return self.log_A[m][int(o)]
        o_vec = outcome_vector(o, self.num_obs[m])
        if soft == "expected":
            return np.tensordot(o_vec, self.log_A[m], axes=1)
        # ln(O . A) with A = exp(log_A), which is A itself unless learning.
        return np.log(np.maximum(np.tensordot(o_vec, np.exp(self.log_A[m]), axes=1), EPS))

    def exact_posterior(
        self, obs: Sequence[Outcome], prior: np.ndarray, soft: SoftRule
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One factor, exact Bayes: q = max(D, EPS) l / sum(max(D, EPS) l) with
        l = exp(L), L = sum_m ln P(o_m | s), i.e. softmax(ln max(D, EPS) + L); returns
        (q, L, max(D, EPS)). L and l of index outcomes are cached per outcome (the same rows
        of ln A summed again otherwise). Should l or the product underflow (a sum not
        positive and finite), q is taken in the log domain."""
        key = index_key(obs)
        rows = None if key is None else self._rows.get(key)
        if rows is None:
            if len(obs) != len(self.A):
                raise ValueError(f"{len(obs)} outcomes for {len(self.A)} modalities")
            if len(self.num_states) != 1:
                raise ValueError(f"one prior for {len(self.num_states)} factors")
            L = self.log_likelihood(0, obs[0], soft)
            for m in range(1, len(obs)):
                L = L + self.log_likelihood(m, obs[m], soft)
            rows = (L, np.exp(L))
            if key is not None:
                if len(self._rows) >= 1024:
                    self._rows.clear()
                self._rows[key] = rows
        L, lik = rows
        floored = np.maximum(prior, EPS)
        joint = floored * lik
        total = np.add.reduce(joint)
        if 0.0 < total < math.inf:
            joint /= total
            return joint, L, floored
        return softmax(np.log(floored) + L), L, floored

    def fused_infer(
        self, obs: Sequence[Outcome], prior: Sequence[np.ndarray], num_iter: int, soft: SoftRule
    ) -> tuple[list[np.ndarray], Callable[[], float], list[np.ndarray]] | None:
        """Parallel fixed-point sweeps fused over factors from the priors D_f: (q(s_f) list,
        accuracy, ln max(D_f, EPS) list) or None; the accuracy E_q[ln P(o | s)] as a
        function, evaluated when F is asked for.

        See :mod:`.fused`; None when the joint state space is too big for it, and on the
        first call (a likelihood used once is not worth tabulating).
        """
        self._inferences += 1
        if self._fused is None:
            if self._inferences < 2:
                return None
            self._fused = FusedTables.build(self) or False
        if self._fused is False:
            return None
        return self._fused.infer(self, obs, prior, num_iter, soft)

    def evidence(self, obs: Sequence[Outcome], soft: SoftRule = "marginal") -> _DenseEvidence:
        if len(obs) != len(self.A):
            raise ValueError(f"{len(obs)} outcomes for {len(self.A)} modalities")
        terms = [
            (deps, self.log_likelihood(m, o, soft))
            for m, (deps, o) in enumerate(zip(self.factors, obs, strict=True))
        ]
        return _DenseEvidence(self.num_states, terms)

    def predict(
        self, qs: Sequence[np.ndarray], index: Sequence[np.ndarray] | None = None
    ) -> list[Prediction]:
        if index is None:
            P = qs[0].shape[0]
            index = [np.arange(P)] * len(qs)
        out = []
        for mods, deps, T in self._groups():
            X, flat = _contract_rows(T, [qs[f] for f in deps], [index[f] for f in deps])
            out.append(Prediction(X[:, :-1], X[:, -1], flat, mods))
        return out

    def _groups(self) -> list[tuple[tuple[int, ...], tuple[int, ...], np.ndarray]]:
        """(modalities, factors, T) to contract together; T = the A's side by side over the
        outcome axis plus one row of summed H[P(o | s)], so one pass predicts them all.

        All modalities share one T over the joint state space while it stays small (fewer
        calls); otherwise each modality keeps its own factors. The joint table is built
        from the second prediction on: a likelihood used once does not pay for it.
        """
        self._predictions += 1
        if self._stacked is None or (self._predictions == 2 and len(self._stacked) > 1):
            nf = len(self.num_states)
            rows = sum(self.num_obs) + 1
            joint = int(np.prod(self.num_states)) * rows <= JOINT_MAX
            if joint and self._predictions >= 2:
                full = [
                    self._broadcast(A, deps) for A, deps in zip(self.A, self.factors, strict=True)
                ]
                H = sum(
                    self._broadcast(h, deps, outcome=False)
                    for h, deps in zip(self.H, self.factors, strict=True)
                )
                T = np.concatenate([*full, np.asarray(H)[None]], axis=0)
                self._stacked = [(tuple(range(len(self.A))), tuple(range(nf)), T)]
            else:
                self._stacked = [
                    ((m,), deps, np.concatenate([A, H[None]], axis=0))
                    for m, (A, H, deps) in enumerate(zip(self.A, self.H, self.factors, strict=True))
                ]
        return self._stacked

    def _broadcast(self, X: np.ndarray, deps: Sequence[int], outcome: bool = True) -> np.ndarray:
        """X over ``deps`` (after an outcome axis if ``outcome``) spread over all factors."""
        lead = 1 if outcome else 0
        order = np.argsort(deps)
        X = np.transpose(X, [*range(lead), *(lead + i for i in order)])
        sorted_deps = [deps[i] for i in order]
        shape = [
            *X.shape[:lead],
            *(n if f in sorted_deps else 1 for f, n in enumerate(self.num_states)),
        ]
        return np.broadcast_to(X.reshape(shape), (*X.shape[:lead], *self.num_states))


def _all_messages(L: np.ndarray, qs: Sequence[np.ndarray]) -> list[np.ndarray]:
    """contract_except(L, qs, i) for every axis i, sharing the partial products of 3-D L."""
    if L.ndim == 3:
        a, b, c = L.shape
        X = L @ qs[2]  # (a, b)
        Y = (qs[0] @ L.reshape(a, b * c)).reshape(b, c)
        return [X @ qs[1], qs[0] @ X, qs[1] @ Y]
    return [contract_except(L, qs, i) for i in range(L.ndim)]


def _unique_rows(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the first row of each distinct row of ``keys`` and the inverse map."""
    if keys.shape[1] == 1:
        _, first, inverse = np.unique(keys[:, 0], return_index=True, return_inverse=True)
    else:
        _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    return first, inverse.reshape(-1)


def _contract_rows(
    T: np.ndarray, rows: Sequence[np.ndarray], index: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Table X[c, o] = sum_s T[o, s_1..s_k] prod_i rows[i][c_i, s_i] over all combinations c
    of distinct rows (K_1 x ... x K_k, flattened with c_1 most significant) and the case
    index[p] of each of the P rows.

    One factor at a time against all its distinct rows, as plain matmuls: for policies that
    are products of per-factor actions this costs the distinct beliefs, not the policies.
    """
    n_o = T.shape[0]
    # A C-ordered right operand: numpy's matmul against a transposed view of a small
    # matrix takes a far slower path.
    X = T.reshape(-1, T.shape[-1]) @ np.ascontiguousarray(rows[-1].T)  # (n_o * n_1.., K_k)
    rest = rows[-1].shape[0]
    for i in range(len(rows) - 2, -1, -1):
        # (batch, n_i, rest) -> (batch, K_i, rest): rows[i] applied to every batch.
        X = rows[i] @ X.reshape(-1, rows[i].shape[1], rest)
        rest *= rows[i].shape[0]
    X = X.reshape(n_o, rest).T
    flat = index[0]
    for i in range(1, len(rows)):
        flat = flat * rows[i].shape[0] + index[i]
    return X, flat
