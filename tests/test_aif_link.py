"""Bayesian model reduction (shared.aif.link) against brute-force integration.

dF = ln int q(theta) r(theta) / p(theta) dtheta is integrated numerically (scipy quad in
1-D, a dense grid in 2-D) and compared with the closed form; plus the identities the
closed form must satisfy and the posterior over discrete states built on it.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import logsumexp
from scipy.stats import multivariate_normal, norm

from shared.aif.continuous import GeneralizedFilter
from shared.aif.link import (
    bmr_log_evidence,
    bmr_reduced_posterior,
    bmr_scalar,
    bmr_shifted_means,
    posterior_over_states,
)


def random_spd(k: int, rng, scale: float = 1.0) -> np.ndarray:
    M = rng.standard_normal((k, k))
    return scale * (M @ M.T / k + 0.5 * np.eye(k))


def test_one_dimensional_equals_quadrature() -> None:
    cases = [  # (qE, qC, pE, pC, rE, rC)
        (0.3, 0.2, 0.0, 4.0, 1.0, 0.5),
        (-1.2, 0.05, 0.5, 1.0, -1.0, 0.1),
        (2.0, 0.5, 0.0, 2.0, 1.0, 2.0),  # reduced = full covariance, other mean
        (0.0, 0.3, 0.0, 1.0, 3.0, 0.3),  # far from the posterior: large negative dF
    ]
    for qE, qC, pE, pC, rE, rC in cases:

        def integrand(t, qE=qE, qC=qC, pE=pE, pC=pC, rE=rE, rC=rC):
            # q r / p evaluated in logs so the tails do not underflow to 0 / 0.
            return np.exp(
                norm.logpdf(t, qE, np.sqrt(qC))
                + norm.logpdf(t, rE, np.sqrt(rC))
                - norm.logpdf(t, pE, np.sqrt(pC))
            )

        brute = np.log(quad(integrand, -30, 30, points=[qE, rE], limit=200, epsabs=0)[0])
        closed = bmr_log_evidence(
            np.array([qE]), [[qC]], np.array([pE]), [[pC]], np.array([rE]), [[rC]]
        )
        assert closed == pytest.approx(brute, abs=1e-8)


def test_the_reduced_posterior_equals_quadrature() -> None:
    """sE and sC of the reduced posterior against the mean and variance of q r / p
    integrated by quadrature; several reduced means at once match one at a time."""
    cases = [(0.3, 0.2, 0.0, 4.0, 1.0, 0.5), (-1.2, 0.05, 0.5, 1.0, -1.0, 0.1)]
    for qE, qC, pE, pC, rE, rC in cases:

        def density(t, qE=qE, qC=qC, pE=pE, pC=pC, rE=rE, rC=rC):
            return np.exp(
                norm.logpdf(t, qE, np.sqrt(qC))
                + norm.logpdf(t, rE, np.sqrt(rC))
                - norm.logpdf(t, pE, np.sqrt(pC))
            )

        def moment(k, f=density, at=(qE, rE)):
            return quad(lambda t: t**k * f(t), -30, 30, points=list(at), limit=200)[0]

        mass = moment(0)
        mean = moment(1) / mass
        var = moment(2) / mass - mean**2
        sE, sC = bmr_reduced_posterior(
            np.array([qE]), [[qC]], np.array([pE]), [[pC]], np.array([rE]), [[rC]]
        )
        assert sE[0] == pytest.approx(mean, abs=1e-8)
        assert sC[0, 0] == pytest.approx(var, abs=1e-8)
    means = np.array([[-1.0], [0.0], [2.0]])
    args = (np.array([0.3]), [[0.2]], np.array([0.0]), [[4.0]])
    sE, _ = bmr_reduced_posterior(*args, means, [[0.5]])
    for row, mu in zip(sE, means, strict=True):
        assert row == pytest.approx(bmr_reduced_posterior(*args, mu, [[0.5]])[0])


def test_the_scalar_reduction_equals_the_general_one_prior_by_prior() -> None:
    """bmr_scalar over reduced priors of different widths at once: each dF_m, sE_m, sV_m
    equals bmr_log_evidence / bmr_reduced_posterior of that prior alone (k = 1), and dF of
    one case equals quadrature; an improper reduced posterior is refused."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        qE, pE = rng.normal(0.0, 1.0, 2)
        qV, pV = rng.uniform(0.01, 0.5), rng.uniform(2.0, 100.0)
        rE, rV = rng.normal(0.0, 1.0, 7), rng.uniform(0.001, 1.0, 7)
        dF, sE, sV = bmr_scalar(qE, qV, pE, pV, rE, rV)
        for m in range(7):
            args = ([qE], [[qV]], [pE], [[pV]], [rE[m]], [[rV[m]]])
            assert dF[m] == pytest.approx(bmr_log_evidence(*args), rel=1e-10, abs=1e-10)
            mean, cov = bmr_reduced_posterior(*args)
            assert sE[m] == pytest.approx(mean[0], rel=1e-10, abs=1e-12)
            assert sV[m] == pytest.approx(cov[0, 0], rel=1e-10)
    qE, qV, pE, pV, rE, rV = 0.3, 0.2, 0.0, 4.0, 1.0, 0.5
    brute = np.log(
        quad(
            lambda t: np.exp(
                norm.logpdf(t, qE, np.sqrt(qV))
                + norm.logpdf(t, rE, np.sqrt(rV))
                - norm.logpdf(t, pE, np.sqrt(pV))
            ),
            -30,
            30,
            points=[qE, rE],
            limit=200,
        )[0]
    )
    assert bmr_scalar(qE, qV, pE, pV, np.array([rE]), np.array([rV]))[0][0] == pytest.approx(
        brute, abs=1e-8
    )
    with pytest.raises(ValueError, match="not proper"):
        bmr_scalar(0.0, 1.0, 0.0, 0.1, np.array([0.0]), np.array([1.0]))  # sP = 1 + 1 - 10


def test_two_dimensional_equals_grid_quadrature() -> None:
    rng = np.random.default_rng(1)
    h = 0.02
    axis = np.arange(-7, 7, h)
    grid = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    for _ in range(3):
        qE, pE, rE = rng.normal(0, 0.7, 2), rng.normal(0, 0.5, 2), rng.normal(0, 0.7, 2)
        qC, pC, rC = random_spd(2, rng, 0.2), random_spd(2, rng, 3.0), random_spd(2, rng, 0.5)
        log_integrand = (
            multivariate_normal(qE, qC).logpdf(grid)
            + multivariate_normal(rE, rC).logpdf(grid)
            - multivariate_normal(pE, pC).logpdf(grid)
        )
        brute = logsumexp(log_integrand) + 2 * np.log(h)
        assert bmr_log_evidence(qE, qC, pE, pC, rE, rC) == pytest.approx(brute, abs=1e-9)


def test_reduced_equal_to_full_gives_zero() -> None:
    rng = np.random.default_rng(2)
    for k in (1, 2, 5):
        qE, pE = rng.standard_normal(k), rng.standard_normal(k)
        qC, pC = random_spd(k, rng, 0.3), random_spd(k, rng, 2.0)
        assert bmr_log_evidence(qE, qC, pE, pC, pE, pC) == pytest.approx(0.0, abs=1e-10)


def test_vectorised_equals_loop_and_design_special_case() -> None:
    rng = np.random.default_rng(3)
    k, m = 2, 64
    qE, pE = rng.standard_normal(k), rng.standard_normal(k)
    qC, pC = random_spd(k, rng, 0.2), random_spd(k, rng, 2.0)
    means, rC = rng.standard_normal((m, k)), random_spd(k, rng, 0.5)
    vectorised = bmr_log_evidence(qE, qC, pE, pC, means, rC)
    loop = np.array([bmr_log_evidence(qE, qC, pE, pC, mu, rC) for mu in means])
    assert vectorised.shape == (m,)
    np.testing.assert_allclose(vectorised, loop, rtol=1e-12, atol=1e-12)
    # Same covariance, shifted means: DESIGN's dF_m equals the general formula.
    general = bmr_log_evidence(qE, qC, pE, pC, means, pC)
    np.testing.assert_allclose(bmr_shifted_means(qE, qC, pE, pC, means), general, atol=1e-10)
    # ... and differs when the covariances do not match (the check can fail).
    assert not np.allclose(bmr_shifted_means(qE, qC, pE, pC, means), vectorised, atol=1e-3)


def test_posterior_over_states_peaks_at_the_nearest_candidate() -> None:
    # A 4 x 4 grid of candidate locations in [-1, 1]^2; the prior (eta) at its centre,
    # broad; the posterior concentrated near one cell centre.
    centres = np.linspace(-0.75, 0.75, 4)
    cands = np.stack(np.meshgrid(centres, centres, indexing="ij"), -1).reshape(-1, 2)
    eta, pC = np.zeros(2), np.eye(2) * 0.5
    qE, qC = np.array([0.3, -0.65]), np.eye(2) * 0.01
    q, dF = posterior_over_states(qE, qC, eta, pC, cands)
    nearest = np.argmin(np.sum((cands - qE) ** 2, 1))
    assert np.argmax(q) == nearest and q.sum() == pytest.approx(1.0)
    # A log prior against the nearest candidate moves the peak; evidence accumulated over
    # time bins sharpens the posterior (the same bin twice = twice the dF).
    log_prior = np.zeros(len(cands))
    log_prior[nearest] = -50.0
    assert np.argmax(posterior_over_states(qE, qC, eta, pC, cands, log_prior)[0]) != nearest
    q2, dF2 = posterior_over_states(qE, qC, eta, pC, cands, accumulated=dF)
    np.testing.assert_allclose(dF2, 2 * dF)
    assert q2[nearest] > q[nearest]
    # The general path (an explicit reduced covariance) gives the same answer when rC = pC.
    q3, _ = posterior_over_states(qE, qC, eta, pC, cands, rC=pC)
    np.testing.assert_allclose(q3, q, atol=1e-12)


def test_filter_posterior_tells_where_the_eye_landed() -> None:
    """DESIGN's oculomotor link end to end: the eye model x' = kappa (v - x), y = x, with a
    broad prior on the cause v at 0; the eye (the generative process) actually rests at
    0.6. The filter's posterior over v in each of the last 20 time bins, reduced against
    candidate locations with DESIGN's formula and accumulated, picks 0.6."""
    kappa, dt = 2.0, 0.05
    filt = GeneralizedFilter(
        lambda x, v: kappa * (v - x),
        lambda x, v: x,
        1,
        1,
        1,
        Pz=np.exp(4),
        Pw=np.exp(4),
        Pv=1.0,
        eta=np.zeros(1),
        n=3,
        d=2,
        s=0.25,
        dt=dt,
    )
    rng = np.random.default_rng(4)
    candidates = np.array([[-0.6], [0.0], [0.6], [1.2]])
    accumulated, means = None, []
    for t in range(120):
        filt.step(np.array([0.6 + 0.002 * rng.standard_normal()]))
        if t >= 100:  # the last time bins of the "saccade"
            qE, qC, pE, pC = filt.cause_moments()
            q, accumulated = posterior_over_states(qE, qC, pE, pC, candidates, None, accumulated)
            means.append(qE[0])
    np.testing.assert_allclose(pC, [[1.0]])  # d = 2: orders uncorrelated, pC = Pi_v^-1
    assert abs(np.mean(means) - 0.6) < 0.1 and qC[0, 0] < 0.1 * pC[0, 0]
    assert np.argmax(q) == 2 and q[2] > 0.9, q
