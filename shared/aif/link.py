"""Bayesian model reduction (BMR): from a continuous Gaussian posterior to discrete states.

A Gaussian posterior q(theta) = N(qE, qC) was obtained under the full prior
p(theta) = N(pE, pC). Under a reduced prior r(theta) = N(rE, rC) the change in log
evidence needs no refitting::

    dF = ln int q(theta) r(theta) / p(theta) dtheta

With precisions P = C^-1 the integrand is Gaussian: the reduced posterior has
sP = qP + rP - pP and mean sE = sP^-1 (qP qE + rP rE - pP pE), and

    dF = 1/2 (ln|qP| + ln|rP| - ln|pP| - ln|sP|)
         - 1/2 (qE' qP qE + rE' rP rE - pE' pP pE - sE' sP sE)

(:func:`bmr_log_evidence`, after spm_log_evidence). With the same covariance and a shifted
mean, rC = pC and rE = eta_m, pE = eta, d = eta_m - eta, this reduces to DESIGN's

    dF_m = (mu_q - eta)' P_p d - 1/2 d' (P_p - P_p S_q P_p) d

(:func:`bmr_shifted_means`). The link to a discrete level (:func:`posterior_over_states`):
each discrete state m is a reduced prior with mean eta_m, and its posterior is
softmax(ln p(m) + sum over time bins of dF_m).
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray


def _logdet_pd(P: Array, what: str) -> float:
    """ln|P| of a symmetric positive-definite P (raises if it is not)."""
    try:
        L = np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        raise ValueError(f"{what} is not positive definite") from None
    return 2.0 * float(np.sum(np.log(np.diag(L))))


def bmr_log_evidence(
    qE: Array, qC: Array, pE: Array, pC: Array, rE: Array, rC: Array
) -> float | Array:
    """Reduced minus full log evidence dF for reduced prior(s) N(rE, rC).

    qE, pE: (k,); qC, pC, rC: (k, k); rE: (k,) for one reduced model or (m, k) for m
    reduced means sharing rC (the return is then (m,)). Requires the reduced posterior
    precision sP = qP + rP - pP to be positive definite (else the integral diverges).
    """
    qE, pE, rE = (np.asarray(a, dtype=float) for a in (qE, pE, rE))
    single = rE.ndim == 1
    rE = np.atleast_2d(rE)
    qP, pP, rP = (np.linalg.inv(np.atleast_2d(C)) for C in (qC, pC, rC))
    sP = qP + rP - pP
    logdets = (
        _logdet_pd(qP, "qP") + _logdet_pd(rP, "rP") - _logdet_pd(pP, "pP") - _logdet_pd(sP, "sP")
    )
    sC = np.linalg.inv(sP)
    # b_m = qP qE - pP pE + rP rE_m, so sE_m' sP sE_m = b_m' sC b_m.
    rPrE = rE @ rP
    b = (qP @ qE - pP @ pE) + rPrE
    quad_s = np.einsum("mi,ij,mj->m", b, sC, b)
    const = qE @ qP @ qE - pE @ pP @ pE + np.einsum("mi,mi->m", rPrE, rE)
    dF = 0.5 * logdets - 0.5 * (const - quad_s)
    return float(dF[0]) if single else dF


def bmr_reduced_posterior(
    qE: Array, qC: Array, pE: Array, pC: Array, rE: Array, rC: Array
) -> tuple[Array, Array]:
    """The reduced posterior N(sE, sC) under reduced prior(s) N(rE, rC), the posterior
    q(theta) r(theta) / p(theta) normalised (the companion of :func:`bmr_log_evidence`):

        sP = qP + rP - pP,  sC = sP^-1,  sE_m = sC (qP qE - pP pE + rP rE_m).

    Shapes as :func:`bmr_log_evidence`: rE (k,) gives sE (k,), rE (m, k) gives (m, k); sC
    (k, k) is shared by the reduced means. Requires sP positive definite."""
    qE, pE, rE = (np.asarray(a, dtype=float) for a in (qE, pE, rE))
    qP, pP, rP = (np.linalg.inv(np.atleast_2d(C)) for C in (qC, pC, rC))
    sP = qP + rP - pP
    _logdet_pd(sP, "sP")  # refuses a reduced posterior that does not exist
    sC = np.linalg.inv(sP)
    sE = (np.atleast_2d(rE) @ rP + (qP @ qE - pP @ pE)) @ sC
    return (sE[0] if rE.ndim == 1 else sE), sC


def bmr_scalar(
    qE: float, qV: float, pE: float, pV: float, rE: Array, rV: Array
) -> tuple[Array, Array, Array]:
    """One-dimensional model reduction against m reduced priors N(rE_m, rV_m), each with
    its own variance: (dF_m, sE_m, sV_m), the closed forms of :func:`bmr_log_evidence` and
    :func:`bmr_reduced_posterior` at k = 1 with precisions as scalars,

        sP_m = 1/qV + 1/rV_m - 1/pV,  sV_m = 1 / sP_m,
        sE_m = sV_m (qE / qV + rE_m / rV_m - pE / pV),
        dF_m = 1/2 (ln qP + ln rP_m - ln pP - ln sP_m)
               - 1/2 (qE^2 qP + rE_m^2 rP_m - pE^2 pP - sE_m^2 sP_m),

    qP = 1/qV, rP_m = 1/rV_m, pP = 1/pV (sE_m^2 sP_m computed as b_m sE_m, b_m = sP_m sE_m),

    vectorised over m (the general forms share one reduced covariance, so m priors of
    different widths took m calls of a few k x k inversions each). ValueError when a
    reduced posterior does not exist (some sP_m <= 0)."""
    rE, rV = np.asarray(rE, dtype=float), np.asarray(rV, dtype=float)
    qP, pP, rP = 1.0 / qV, 1.0 / pV, 1.0 / rV
    sP = qP + rP - pP
    if not (qP > 0 and pP > 0 and np.all(rP > 0) and np.all(sP > 0)):
        raise ValueError("a reduced posterior of the one-dimensional model is not proper")
    b = qP * qE - pP * pE + rP * rE
    sE = b / sP
    logdets = np.log(qP) + np.log(rP) - np.log(pP) - np.log(sP)
    dF = 0.5 * logdets - 0.5 * (qE * qE * qP + rE * rE * rP - pE * pE * pP - b * sE)
    return dF, sE, 1.0 / sP


def bmr_shifted_means(qE: Array, qC: Array, pE: Array, pC: Array, candidate_means: Array) -> Array:
    """dF_m = (mu_q - eta)' P_p d - 1/2 d' (P_p - P_p S_q P_p) d, d = eta_m - eta.

    The special case of :func:`bmr_log_evidence` with rC = pC (the reduced priors keep the
    full prior's covariance and move its mean to eta_m); candidate_means (m, k) -> (m,).
    """
    qE, pE = np.asarray(qE, dtype=float), np.asarray(pE, dtype=float)
    P = np.linalg.inv(np.atleast_2d(pC))
    d = np.atleast_2d(np.asarray(candidate_means, dtype=float)) - pE
    curvature = P - P @ np.atleast_2d(qC) @ P
    return d @ (P @ (qE - pE)) - 0.5 * np.einsum("mi,ij,mj->m", d, curvature, d)


def softmax(x: Array) -> Array:
    e = np.exp(x - np.max(x))
    return e / e.sum()


def posterior_over_states(
    qE: Array,
    qC: Array,
    pE: Array,
    pC: Array,
    candidate_means: Array,
    log_prior: Array | None = None,
    accumulated: Array | None = None,
    rC: Array | None = None,
) -> tuple[Array, Array]:
    """Posterior over discrete states m from a continuous posterior, by model reduction.

    q(m) = softmax(ln p(m) + sum_t dF_m(t)): dF_m for this time bin is added to
    ``accumulated`` (the sum over earlier bins; None for the first), so several bins of
    one discrete epoch (the time bins of a saccade) combine by passing the returned sum
    back in. Reduced priors: means candidate_means (m, k), covariance rC (default pC,
    DESIGN's shifted-mean case). log_prior: ln p(m), default uniform.
    Returns (q(m), accumulated dF_m).
    """
    if rC is None:
        dF = bmr_shifted_means(qE, qC, pE, pC, candidate_means)
    else:
        dF = np.atleast_1d(bmr_log_evidence(qE, qC, pE, pC, candidate_means, rC))
    total = dF if accumulated is None else np.asarray(accumulated, dtype=float) + dF
    prior = np.zeros(total.size) if log_prior is None else np.asarray(log_prior, dtype=float)
    return softmax(prior + total), total
