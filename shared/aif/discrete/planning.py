"""Planning: expected free energy of policies, the policy posterior, actions.

For a policy pi (a sequence of actions u_t, one per factor) the predicted states roll out
factor by factor from the current posterior, q(s_f, t+1 | pi) = B_f[:, :, u_f,t] q(s_f, t | pi)
(the first step acts on q(s) itself), and

    G(pi) = sum_t  KL[q(o_t | pi) || softmax(C)]            (risk)
                 + E_q(s_t | pi)[H[P(o_t | s_t)]]           (ambiguity)
                 - sum_m q(o_m,t | pi) . (W_m . q(s_t | pi))  (novelty, optional)

with q(o_t | pi) = sum_s P(o | s) prod_f q(s_f, t | pi) under the mean field and
W = ln(sum a) - ln a + psi(a + 1) - psi(sum a + 1) from A's Dirichlet counts a.

pymdp 1.x scores policies by "neg_efe" = sum_t H[q(o_t)] - E_q(s_t)[H[P(o | s)]] +
q(o_t) . C: its state information gain (in the form H[q(o)] - E_q(s) H[P(o | s)], which
is the mutual information of s and o when q(s) is the joint; both it and we evaluate q(o)
and the expectation under the same product of marginals) plus utility. Since
-H[q(o)] - q(o) . C = KL[q(o) || exp C] when C is normalised (C = ln softmax(C)), risk +
ambiguity is exactly -neg_efe, term by term; with an unnormalised C they differ by the log
normaliser of C per step, the same for every policy, so q(pi) does not change.

Policies are an int array (n_policies, horizon, n_factors); all of them roll out together
(one batched matmul per factor and step), and each distinct prefix is computed once.
Policies used again with the same dense likelihood compute G from tables built once for
the pair (:mod:`.tables`): the same G, fewer calls.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from itertools import product
from typing import Any

import numpy as np

from .inference import as_likelihood
from .likelihood import DenseLikelihood, Likelihood, _contract_rows, _unique_rows
from .maths import EPS, log_stable, novelty_weights, softmax
from .tables import PolicyTables


def construct_policies(num_controls: Sequence[int], horizon: int = 1) -> np.ndarray:
    """Every sequence of joint actions: int array (prod(num_controls) ** horizon, horizon, nf)."""
    joint = np.array(list(product(*[range(n) for n in num_controls])), dtype=np.int64)
    seqs = np.array(list(product(range(len(joint)), repeat=horizon)), dtype=np.int64)
    return joint[seqs]


class Policies:
    """Policies (n_policies, horizon, n_factors) with their roll-out plan, built once.

    A factor's predicted states depend only on its own actions so far, so each distinct
    prefix of them rolls out once: per factor and step, ``plan[f][t]`` holds the action u
    and parent prefix of each distinct prefix and the prefix of each policy.
    """

    def __init__(self, policies: np.ndarray):
        arr = np.asarray(policies, dtype=np.int64)
        self.array = arr[:, None, :] if arr.ndim == 2 else arr
        P, T, nf = self.array.shape
        self.plan: list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = []
        for f in range(nf):
            steps = []
            inv_prev = np.zeros(P, dtype=np.int64)
            for t in range(T):
                first, inv = _unique_rows(self.array[:, : t + 1, f])
                steps.append((self.array[first, t, f], inv_prev[first], inv))
                inv_prev = inv
            self.plan.append(steps)
        # Per likelihood (by identity, held weakly): its PolicyTables, or None once seen.
        self._tables: dict[int, tuple[weakref.ref, PolicyTables | None]] = {}

    def __len__(self) -> int:
        return self.array.shape[0]

    def tables(self, lik: DenseLikelihood) -> PolicyTables | None:
        """The tabulated G of these policies under ``lik``, built on its second use with
        them (a likelihood used once is not worth tabulating); None before."""
        entry = self._tables.get(id(lik))
        if entry is not None and entry[0]() is lik:
            if entry[1] is None:
                entry = (entry[0], PolicyTables(lik, self))
                self._tables[id(lik)] = entry
            return entry[1]
        if len(self._tables) >= 8:
            self._tables = {k: v for k, v in self._tables.items() if v[0]() is not None}
            if len(self._tables) >= 8:
                self._tables.clear()
        self._tables[id(lik)] = (weakref.ref(lik), None)
        return None


def rollout(
    B: Sequence[np.ndarray],
    qs: Sequence[np.ndarray],
    policies: Policies,
    b: Sequence[np.ndarray] | None = None,
) -> tuple[list[tuple[list[np.ndarray], list[np.ndarray]]], np.ndarray]:
    """Per step t: the distinct q(s_f, t | pi) per factor, (K_f, n_f), and each policy's row;
    and the B novelty per policy (zeros without Dirichlet counts ``b``). B[f] is a dense
    (n, n, n_u) array or a list of n_u operators (see :func:`_step_prefixes`).

    q(s_f, t+1 | pi) = B_f[:, :, u_f,t] q(s_f, t | pi), one batched matrix-vector product
    per factor and step over the distinct prefixes. The novelty of B (as pymdp's) is
    sum_t,f q(s_f, t+1 | pi) . (W_f[:, :, u_f,t] q(s_f, t | pi)), W from the counts b_f.
    """
    P, T, _ = policies.array.shape
    novelty = np.zeros(P)
    steps: list[tuple[list[np.ndarray], list[np.ndarray]]] = [([], []) for _ in range(T)]
    for f, plan in enumerate(policies.plan):
        Bf = B[f] if isinstance(B[f], list | tuple) else np.asarray(B[f], dtype=np.float64)
        if b is not None and isinstance(Bf, list | tuple):
            raise ValueError("B novelty needs dense transitions (n, n, n_u)")
        Wf = None if b is None else novelty_weights(np.asarray(b[f], dtype=np.float64))
        q_prev = np.asarray(qs[f], dtype=np.float64)[None]
        for t, (u, parent, inv) in enumerate(plan):
            if t == 0 and not isinstance(Bf, list | tuple):
                # Every prefix starts from q(s): B_f[:, :, u] q for all u at once, then gather.
                q_next = (Bf.transpose(0, 2, 1) @ q_prev[0]).T[u]
            else:
                q_next = _step_prefixes(Bf, u, q_prev[parent])
            if Wf is not None:
                gain = np.einsum("ki,ijk,kj->k", q_next, Wf[:, :, u], q_prev[parent])
                novelty += gain[inv]
            steps[t][0].append(q_next)
            steps[t][1].append(inv)
            q_prev = q_next
    return steps, novelty


def _step_prefixes(Bf: np.ndarray | Sequence[Any], u: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rows B_f[:, :, u_k] q_k: one matrix product per distinct action (gathering
    B_f[:, :, u] per prefix would copy an n x n matrix for each). Bf is a dense (n, n, n_u)
    array or one operator per action (anything with ``op @ X`` for X (n, k): a scipy
    sparse matrix or LinearOperator for a large, sparse factor)."""
    out = np.empty((len(u), q.shape[1]))
    for action in np.unique(u):
        rows = u == action
        if isinstance(Bf, list | tuple):
            out[rows] = np.asarray(Bf[action] @ q[rows].T).T
        else:
            out[rows] = q[rows] @ Bf[:, :, action].T
    return out


def expected_free_energy(
    A: Likelihood | Sequence[np.ndarray],
    B: Sequence[np.ndarray],
    C: Sequence[np.ndarray],
    qs: Sequence[np.ndarray],
    policies: np.ndarray | Policies,
    *,
    A_factor_list: Sequence[Sequence[int]] | None = None,
    a: Sequence[np.ndarray] | None = None,
    b: Sequence[np.ndarray] | None = None,
    terms: bool = False,
) -> np.ndarray | tuple[np.ndarray, dict[str, np.ndarray]]:
    """G (n_policies,): risk + ambiguity (- novelty when Dirichlet counts ``a`` of A and/or
    ``b`` of B are given; pass their means as A and B).

    C[m] are log preferences, (n_o,) or (horizon, n_o) per step; pass them through
    :func:`normalise_C` first for the risk to be a KL divergence. ``terms`` also returns the
    per-policy "risk", "ambiguity" and "novelty" summed over the horizon.
    """
    lik = as_likelihood(A, A_factor_list)
    if not isinstance(policies, Policies):
        policies = Policies(policies)
    if a is None and b is None and not terms and isinstance(lik, DenseLikelihood):
        tables = policies.tables(lik)
        if tables is not None:
            G = tables.expected_free_energy(B, C, qs)
            if G is not None:
                return G
    P, T, _ = policies.array.shape
    steps, novelty = rollout(B, qs, policies, b)
    W = None if a is None else [novelty_weights(np.asarray(x, dtype=np.float64)) for x in a]
    risk = np.zeros(P)
    ambiguity = np.zeros(P)
    G = np.zeros(P)
    for t in range(T):
        rows, index = steps[t]
        for pred in lik.predict(rows, index):
            c = np.concatenate([_preference(C[m], t) for m in pred.modalities])
            # KL[q(o) || exp C] = q(o) . (ln q(o) - C), per distinct case, then gathered.
            r = (pred.qo * (np.log(np.maximum(pred.qo, EPS)) - c)).sum(axis=1)
            if terms:
                risk += r[pred.index]
                ambiguity += pred.ambiguity[pred.index]
            else:
                G += (r + pred.ambiguity)[pred.index]
        if W is not None:
            novelty += _novelty(W, lik, rows, index)
    G = G - novelty
    if terms:
        G = risk + ambiguity - novelty
        return G, {"risk": risk, "ambiguity": ambiguity, "novelty": novelty}
    return G


def _preference(c: np.ndarray, t: int) -> np.ndarray:
    """C_m at policy step t: the row t of a (horizon, n_o) C, else C itself."""
    c = np.asarray(c, dtype=np.float64)
    return c[t] if c.ndim > 1 else c


def _novelty(
    W: Sequence[np.ndarray],
    lik: Likelihood,
    rows: Sequence[np.ndarray],
    index: Sequence[np.ndarray],
) -> np.ndarray:
    """sum_m q(o_m) . (W_m . q(s)) per policy (pymdp's and SPM's form of the A novelty)."""
    A, factors = getattr(lik, "A", None), getattr(lik, "factors", None)
    if A is None or factors is None:
        raise ValueError("novelty needs a dense likelihood (its A and factor lists)")
    total = np.zeros(index[0].shape[0])
    for a_m, w, deps in zip(A, W, factors, strict=True):
        X, flat = _contract_rows(
            np.concatenate([a_m, w], axis=0), [rows[f] for f in deps], [index[f] for f in deps]
        )
        n_o = a_m.shape[0]
        total += np.sum(X[:, :n_o] * X[:, n_o:], axis=1)[flat]
    return total


def policy_posterior(G: np.ndarray, gamma: float = 1.0, E: np.ndarray | None = None) -> np.ndarray:
    """q(pi) = softmax(ln E - gamma G); E the prior over policies (uniform when None)."""
    logits = -gamma * np.asarray(G, dtype=np.float64)
    if E is not None:
        logits = logits + log_stable(np.asarray(E, dtype=np.float64))
    return softmax(logits)


def action_marginals(
    q_pi: np.ndarray, policies: np.ndarray, num_controls: Sequence[int]
) -> list[np.ndarray]:
    """P(u_f) = sum_pi q(pi) [pi's first action on factor f = u], per factor."""
    policies = np.asarray(policies)
    first = policies[:, 0, :] if policies.ndim == 3 else policies
    return [np.bincount(first[:, f], weights=q_pi, minlength=n) for f, n in enumerate(num_controls)]


def select_action(
    marginals: Sequence[np.ndarray],
    alpha: float | None = None,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """One action per factor: argmax P(u_f), or a sample from softmax(alpha ln P(u_f)).

    Sampling needs ``alpha`` (the action precision) and a seeded ``rng``.
    """
    if alpha is None:
        return np.array([int(np.argmax(p)) for p in marginals])
    if rng is None:
        raise ValueError("sampled actions need a seeded numpy Generator")
    return np.array([int(rng.choice(p.size, p=softmax(alpha * log_stable(p)))) for p in marginals])
