"""State inference: mean-field fixed-point iteration over hidden factors.

q(s) = prod_f q(s_f) minimises the variational free energy

    F = sum_f E_q[ln q(s_f) - ln D_f(s_f)] - E_q(s)[ln P(o | s)]

(D_f the prior, e.g. the empirical prior B q(s_{t-1})). Its stationary point per factor is

    ln q(s_f) = ln D_f + sum_m E_{q(s\\f)}[ln P(o_m | s)]   (then normalised),

iterated from uniform q. ``schedule="parallel"`` updates every factor from the previous
iterate at once (pymdp 1.x's FPI, so the two agree iteration for iteration);
``"sequential"`` updates one factor after another (coordinate descent: F never increases).
One factor needs one step: q(s) = softmax(ln D + ln P(o | s)), exact Bayes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np

from .likelihood import DenseLikelihood, Likelihood, Outcome, SoftRule
from .maths import EPS, log_stable, softmax


class Posterior:
    """q(s_f) per factor, the free energy F of that q, and the iterations used.

    F may be given as a function, evaluated on first access (the fused path: most callers
    never read it, so they do not pay for it).
    """

    def __init__(
        self,
        qs: list[np.ndarray],
        F: float | Callable[[], float],
        iterations: int,
        F_trace: list[float] | None = None,
    ):
        self.qs, self._F, self.iterations, self.F_trace = qs, F, iterations, F_trace

    @property
    def F(self) -> float:
        if callable(self._F):
            self._F = float(self._F())
        return self._F


def as_likelihood(
    A: Likelihood | Sequence[np.ndarray], A_factor_list: Sequence[Sequence[int]] | None = None
) -> Likelihood:
    """A likelihood object as it is, or dense arrays A[m] wrapped in :class:`DenseLikelihood`."""
    if hasattr(A, "evidence") and hasattr(A, "predict"):
        return A  # type: ignore[return-value]
    return DenseLikelihood(A, A_factor_list)  # type: ignore[arg-type]


def free_energy(
    qs: Sequence[np.ndarray], log_prior: Sequence[np.ndarray], accuracy: float
) -> float:
    """F = sum_f q_f . (ln q_f - ln D_f) - E_q[ln P(o | s)]."""
    complexity = sum(float(q @ (log_stable(q) - lp)) for q, lp in zip(qs, log_prior, strict=True))
    return complexity - accuracy


def _log_prior(prior: Sequence[np.ndarray]) -> list[np.ndarray]:
    """ln max(D_f, EPS) per factor."""
    return [np.log(np.maximum(np.asarray(p, dtype=np.float64), EPS)) for p in prior]


def infer_states(
    A: Likelihood | Sequence[np.ndarray],
    obs: Sequence[Outcome],
    prior: Sequence[np.ndarray],
    num_iter: int = 16,
    *,
    A_factor_list: Sequence[Sequence[int]] | None = None,
    soft: SoftRule = "marginal",
    schedule: Literal["parallel", "sequential"] = "parallel",
    tol: float = 0.0,
    trace: bool = False,
) -> Posterior:
    """Posterior marginals q(s_f) given one outcome per modality (index or categorical vector).

    A: dense arrays A[m] (with ``A_factor_list``) or a :class:`Likelihood`; prior: D_f per
    factor. Iteration stops after ``num_iter`` sweeps (as pymdp), or earlier once no q(s_f)
    moves by more than ``tol`` > 0. ``trace`` records F after each sweep. A
    :class:`DenseLikelihood` used again (keep the object) whose joint state space is small
    runs the parallel sweeps fused (one product, one division and one exp per sweep on
    tables of the likelihood, :mod:`.fused`); one factor takes its exact posterior in one
    step. The results are the same, faster. F is evaluated when first read.
    """
    lik = as_likelihood(A, A_factor_list)
    nf = len(prior)
    if nf == 1 and not trace:
        exact = getattr(lik, "exact_posterior", None)
        if exact is not None:
            # Exact Bayes from the summed rows of ln A (see DenseLikelihood.exact_posterior).
            q, L, floored = exact(obs, prior[0], soft)
            return Posterior([q], lambda: free_energy([q], [np.log(floored)], float(q @ L)), 1)
    elif schedule == "parallel" and not trace and tol <= 0:
        fused = getattr(lik, "fused_infer", None)
        out = None if fused is None else fused(obs, prior, num_iter, soft)
        if out is not None:
            qs_f, accuracy, lp_f = out
            return Posterior(qs_f, lambda: free_energy(qs_f, lp_f, accuracy()), num_iter)
    log_prior = _log_prior(prior)
    ev = lik.evidence(obs, soft)
    if nf == 1:
        # Exact Bayes: the message does not depend on q.
        qs = [softmax(log_prior[0] + ev.messages([np.ones_like(log_prior[0])])[0])]
        F = free_energy(qs, log_prior, ev.accuracy(qs))
        return Posterior(qs, F, 1, [F] if trace else None)
    qs = [np.full(lp.shape, 1.0 / lp.size) for lp in log_prior]
    F_trace: list[float] | None = [] if trace else None
    it = 0
    while it < num_iter:
        it += 1
        if schedule == "parallel":
            msgs = ev.messages(qs)
            new = [softmax(lp + m) for lp, m in zip(log_prior, msgs, strict=True)]
        else:
            new = list(qs)
            for f in range(nf):
                new[f] = softmax(log_prior[f] + ev.messages(new)[f])
        moved = max(float(np.max(np.abs(n - q))) for n, q in zip(new, qs, strict=True))
        qs = new
        if F_trace is not None:
            F_trace.append(free_energy(qs, log_prior, ev.accuracy(qs)))
        if moved <= tol:
            break
    F = free_energy(qs, log_prior, ev.accuracy(qs))
    return Posterior(qs, F, it, F_trace)
