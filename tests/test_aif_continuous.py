"""Generalised filter (shared.aif.continuous) against references.

- temporal precision: S_ij = (-1)^i rho^(i+j)(0) evaluated directly (Hermite polynomials);
- local linearisation and the numpy matrix exponential against scipy and an ODE solver;
- linear-Gaussian systems: state RMSE against a Kalman filter discretised exactly (expm),
  within 10% on white noise, better on smooth noise;
- a 1-D reach: action alone drives a plant with no dynamics of its own to the cause's prior.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import hermite_e
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from shared.aif.continuous import (
    GeneralizedFilter,
    expm_small,
    local_linear_step,
    temporal_precision,
)

# -- references written here ------------------------------------------------------------


def rho_derivative_at_zero(k: int, s: float) -> float:
    """d^k/dh^k exp(-h^2 / (2 sigma^2)) at 0 = (-1/sigma)^k He_k(0), sigma^2 = 2 s^2."""
    sigma = np.sqrt(2.0) * s
    return (-1.0 / sigma) ** k * hermite_e.hermeval(0.0, [0.0] * k + [1.0])


def discretise(A: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Phi = expm(A dt), Qd = int_0^dt expm(A t) Qc expm(A t)' dt (Van Loan's block expm)."""
    m = A.shape[0]
    M = np.zeros((2 * m, 2 * m))
    M[:m, :m] = -A
    M[:m, m:] = Qc
    M[m:, m:] = A.T
    E = expm(M * dt)
    Phi = E[m:, m:].T
    return Phi, Phi @ E[:m, m:]


def kalman(ys, Phi, Qd, C, Rd) -> np.ndarray:
    """Filtered means x_(t|t) of the discrete-time Kalman filter."""
    x, P = np.zeros(Phi.shape[0]), np.eye(Phi.shape[0])
    out = []
    for y in ys:
        K = P @ C.T @ np.linalg.inv(C @ P @ C.T + Rd)
        x = x + K @ (y - C @ x)
        P = (np.eye(x.size) - K @ C) @ P
        out.append(x)
        x, P = Phi @ x, Phi @ P @ Phi.T + Qd
    return np.array(out)


def simulate_white(A, C, Qc, r, T, rng) -> tuple[np.ndarray, np.ndarray]:
    """The exact discretisation driven by white noise: the Kalman filter's own model."""
    Phi, Qd = discretise(A, Qc, 1.0)
    L = np.linalg.cholesky(Qd)
    x, xs, ys = np.zeros(A.shape[0]), [], []
    for _ in range(T):
        xs.append(x)
        ys.append(C @ x + np.sqrt(r) * rng.standard_normal(C.shape[0]))
        x = Phi @ x + L @ rng.standard_normal(x.size)
    return np.array(xs), np.array(ys)


def smooth_noise(samples: int, m: int, s: float, h: float, rng) -> np.ndarray:
    """Unit-variance noise with autocorrelation exp(-t^2 / (4 s^2)), sampled every h.

    White noise convolved with the Gaussian kernel exp(-t^2 / (2 s^2)) (the kernel's own
    autocorrelation is the Gaussian of variance 2 s^2).
    """
    half = int(np.ceil(4 * s / h))
    t = np.arange(-half, half + 1) * h
    kernel = np.exp(-(t**2) / (2 * s**2))
    kernel /= np.sqrt(np.sum(kernel**2))
    white = rng.standard_normal((samples + 2 * half, m))
    return np.stack([np.convolve(white[:, j], kernel, mode="valid") for j in range(m)], 1)


def simulate_smooth(A, C, sw, sz, s, T, rng, sub=10) -> tuple[np.ndarray, np.ndarray]:
    """x' = A x + w on a fine grid (dt / sub, w held per sub-step), y = C x + z at dt = 1."""
    m, h = A.shape[0], 1.0 / sub
    Phi = expm(A * h)
    M = np.zeros((2 * m, 2 * m))
    M[:m, :m], M[:m, m:] = A, np.eye(m)
    Gam = expm(M * h)[:m, m:]
    w = sw * smooth_noise(T * sub, m, s, h, rng)
    z = sz * smooth_noise(T, C.shape[0], s, 1.0, rng)
    x, xs, ys = np.zeros(m), [], []
    for k in range(T):
        xs.append(x)
        ys.append(C @ x + z[k])
        for j in range(sub):
            x = Phi @ x + Gam @ w[k * sub + j]
    return np.array(xs), np.array(ys)


def linear_filter(A, C, Pz, Pw, s, n=3) -> GeneralizedFilter:
    nx, ny = A.shape[0], C.shape[0]
    return GeneralizedFilter(
        lambda x, v: A @ x,
        lambda x, v: C @ x,
        nx,
        1,
        ny,
        Pz=Pz,
        Pw=Pw,
        n=n,
        d=1,
        s=s,
        dt=1.0,
        df_dx=lambda x, v: A,
        df_dv=lambda x, v: np.zeros((nx, 1)),
        dg_dx=lambda x, v: C,
        dg_dv=lambda x, v: np.zeros((ny, 1)),
    )


def rmse(est: np.ndarray, true: np.ndarray, burn: int = 100) -> float:
    return float(np.sqrt(np.mean((est[burn:] - true[burn:]) ** 2)))


def run(filt: GeneralizedFilter, ys: np.ndarray) -> np.ndarray:
    return np.array([filt.step(y) for y in ys])


# -- pieces ----------------------------------------------------------------------------


@pytest.mark.parametrize("s", [0.25, 0.5, 1.0, 2.0])
def test_temporal_precision_is_the_autocorrelation_derivatives(s: float) -> None:
    for n in (1, 2, 3, 4):
        S, R = temporal_precision(n, s)
        direct = np.array(
            [[(-1) ** i * rho_derivative_at_zero(i + j, s) for j in range(n)] for i in range(n)]
        )
        np.testing.assert_allclose(S, direct, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(R @ S, np.eye(n), atol=1e-9)
    # Known small orders: Var z = 1, Var z' = 1/(2 s^2), Cov(z, z'') = -1/(2 s^2).
    S, R = temporal_precision(3, s)
    assert S[1, 1] == pytest.approx(1 / (2 * s**2))
    assert S[0, 2] == pytest.approx(-1 / (2 * s**2))
    assert R[0, 0] == pytest.approx(1.5)


def test_matrix_exponential_matches_scipy() -> None:
    rng = np.random.default_rng(3)
    for scale in (1e-3, 0.3, 3.0, 30.0, 300.0):
        A = rng.standard_normal((12, 12)) * scale / np.sqrt(12)
        A -= np.eye(12) * scale  # keep it stable so the entries stay finite
        np.testing.assert_allclose(expm_small(A), expm(A), rtol=1e-9, atol=1e-12)


def test_local_linearisation_is_exact_for_a_linear_flow() -> None:
    rng = np.random.default_rng(4)
    dt = 0.7
    nilpotent = np.eye(4, k=1)  # singular J: the closed form J^-1 does not exist
    for J in (rng.standard_normal((4, 4)) - 2 * np.eye(4), nilpotent, np.zeros((4, 4))):
        u0, c = rng.standard_normal(4), rng.standard_normal(4)
        f0 = J @ u0 + c  # du/dt = J u + c, the flow at u0
        exact = solve_ivp(lambda t, u, J=J, c=c: J @ u + c, (0, dt), u0, rtol=1e-11, atol=1e-12).y[
            :, -1
        ]
        np.testing.assert_allclose(u0 + local_linear_step(f0, J, dt), exact, atol=1e-8)
        if abs(np.linalg.det(J)) > 1e-6:
            closed = (expm(dt * J) - np.eye(4)) @ np.linalg.solve(J, f0)
            np.testing.assert_allclose(local_linear_step(f0, J, dt), closed, atol=1e-10)


def test_sensed_orders_mask_the_generalised_precision() -> None:
    """orders = (n, 1): channel 1 keeps only its order-0 precision R_00 Pz; channel 0 and
    every other entry of kron(R, Pz) unchanged; orders = (n, n) is no mask at all."""
    A, C = np.array([[0.0, 1.0], [0.0, -1.0]]), np.eye(2)
    filt = linear_filter(A, C, np.array([4.0, 9.0]), np.ones(2), s=0.5)
    full = np.kron(filt.R, np.diag([4.0, 9.0]))
    filt.set_sensory_precision(np.array([4.0, 9.0]), orders=np.array([3, 1]))
    masked = filt.Pi_y
    sensed = np.array([True, True, True, False, True, False])  # order-major: (order, channel)
    assert np.array_equal(masked[np.ix_(sensed, sensed)], full[np.ix_(sensed, sensed)])
    assert not masked[~sensed].any() and not masked[:, ~sensed].any()
    filt.set_sensory_precision(np.array([4.0, 9.0]), orders=np.array([3, 3]))
    assert np.array_equal(filt.Pi_y, full)


def test_numerical_jacobians_follow_the_analytic_ones() -> None:
    def f(x, v):
        return np.array([x[1], -np.sin(x[0]) - 0.3 * x[1] + v[0]])

    def g(x, v):
        return np.array([np.tanh(x[0])])

    rng = np.random.default_rng(5)
    kw = dict(nx=2, nv=1, ny=1, Pz=100.0, Pw=10.0, Pv=1.0, n=3, d=2, s=0.5, dt=0.1)
    numeric = GeneralizedFilter(f, g, **kw)
    analytic = GeneralizedFilter(
        f,
        g,
        **kw,
        df_dx=lambda x, v: np.array([[0.0, 1.0], [-np.cos(x[0]), -0.3]]),
        df_dv=lambda x, v: np.array([[0.0], [1.0]]),
        dg_dx=lambda x, v: np.array([[1 - np.tanh(x[0]) ** 2, 0.0]]),
        dg_dv=lambda x, v: np.zeros((1, 1)),
    )
    for t in range(100):
        y = np.array([np.tanh(np.sin(0.1 * t))]) + 0.05 * rng.standard_normal(1)
        np.testing.assert_allclose(numeric.step(y), analytic.step(y), atol=1e-6)
    np.testing.assert_allclose(numeric.cov, analytic.cov, rtol=1e-5, atol=1e-8)
    assert np.all(np.linalg.eigvalsh(analytic.cov) > 0)


# -- against the Kalman filter ---------------------------------------------------------

OSCILLATOR = (np.array([[-0.25, 1.0], [-0.5, -0.25]]), np.array([[1.0, 0.0]]))
CHAIN = (
    np.array([[-0.5, 1.0, 0.0], [0.0, -0.5, 1.0], [-0.3, 0.0, -0.5]]),
    np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
)


@pytest.mark.parametrize("system", [OSCILLATOR, CHAIN], ids=["2 states 1 output", "3 states 2"])
def test_white_noise_rmse_within_ten_percent_of_kalman(system) -> None:
    """White noise is the Kalman filter's own model (it is optimal there); the filter's
    precisions are hyperparameters of a different (continuous, local) scheme, so they
    are scaled by a small grid fitted on a training run and judged on a fresh one."""
    A, C = system
    rng = np.random.default_rng(6)
    Qc, r = 0.1 * np.eye(A.shape[0]), 0.1
    Phi, Qd = discretise(A, Qc, 1.0)
    train, test = simulate_white(A, C, Qc, r, 800, rng), simulate_white(A, C, Qc, r, 3000, rng)
    s = 0.5  # white at the sampling interval: s = dt / 2

    def gf_rmse(scale_w: float, scale_z: float, data) -> float:
        filt = linear_filter(A, C, scale_z / r, scale_w / np.diag(Qd), s)
        return rmse(run(filt, data[1]), data[0])

    grid = [(w, z) for w in (1.0, 4.0, 16.0) for z in (0.25, 1.0)]
    best = min(grid, key=lambda wz: gf_rmse(*wz, train))
    ours = gf_rmse(*best, test)
    reference = rmse(kalman(test[1], Phi, Qd, C, r * np.eye(C.shape[0])), test[0])
    assert ours <= 1.10 * reference, (ours, reference, best)


def test_smooth_noise_rmse_beats_kalman() -> None:
    """Noise with the filter's smoothness s: the filter, told the true noise variances,
    beats a Kalman filter given the empirical one-step noise covariance and then its best
    scaling of Q and R on a training run."""
    A, C = OSCILLATOR
    rng = np.random.default_rng(7)
    s, sw, sz = 2.0, 0.3, 0.3
    train = simulate_smooth(A, C, sw, sz, s, 1000, rng)
    test = simulate_smooth(A, C, sw, sz, s, 3000, rng)
    Phi = expm(A)
    Qd = np.cov((train[0][1:] - train[0][:-1] @ Phi.T).T)

    def kf_rmse(scale_q: float, scale_r: float, data) -> float:
        return rmse(kalman(data[1], Phi, scale_q * Qd, C, scale_r * sz**2 * np.eye(1)), data[0])

    grid = [(q, z) for q in (0.25, 0.5, 1.0, 2.0, 4.0) for z in (0.25, 0.5, 1.0, 2.0, 4.0)]
    best = min(grid, key=lambda qz: kf_rmse(*qz, train))
    reference = kf_rmse(*best, test)
    ours = rmse(run(linear_filter(A, C, 1 / sz**2, 1 / sw**2, s), test[1]), test[0])
    assert ours < 0.95 * reference, (ours, reference, best)


# -- action ----------------------------------------------------------------------------


@pytest.mark.parametrize("target", [1.0, -0.6])
def test_action_alone_reaches_the_prior_on_the_cause(target: float) -> None:
    """Plant x_p' = a (no dynamics of its own), sensed y = x_p + noise. The model believes
    x' = kappa (v - x) with the prior v ~ N(target, Pi_v^-1); the declared effect of action
    is on y' (a moves the hand). Only action can move the plant, and it reaches the target."""
    rng = np.random.default_rng(8)
    dt, kappa = 0.05, 2.0
    filt = GeneralizedFilter(
        lambda x, v: kappa * (v - x),
        lambda x, v: x,
        1,
        1,
        1,
        Pz=np.exp(6),
        Pw=np.exp(4),
        Pv=np.exp(8),
        eta=np.array([target]),
        n=3,
        d=2,
        s=0.1,
        dt=dt,
        dy_da=np.array([[0.0], [1.0], [0.0]]),
        Pa=1e-2,
    )
    plant, trajectory = 0.0, []
    for _ in range(300):
        filt.step(np.array([plant + 0.01 * rng.standard_normal()]))
        a = filt.action()[0]
        for _ in range(10):  # the generative process, integrated here, finer than dt
            plant += a * dt / 10
        trajectory.append(plant)
    trajectory = np.array(trajectory)
    assert abs(trajectory[0]) < 0.1  # it starts away from the target ...
    assert np.max(np.abs(trajectory[-100:] - target)) < 0.05  # ... and stays there
    # Without the declared effect, no action: the same filter cannot move anything.
    with pytest.raises(ValueError):
        linear_filter(*OSCILLATOR, 1.0, 1.0, 0.5).action()


def test_bench_reports_its_figures() -> None:
    from aifpong.bench.continuous import bench_continuous

    figures = bench_continuous(quick=True)
    for key in ("gf_step_us", "gf_step_numeric_us", "gf_action_us", "bmr_us", "bmr_shifted_us"):
        assert isinstance(figures[key], float) and figures[key] > 0, key
