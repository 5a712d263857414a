"""Generalised filter (shared.aif.continuous) against references.

- temporal precision: S_ij = (-1)^i rho^(i+j)(0) evaluated directly (Hermite polynomials);
- local linearisation and the numpy matrix exponential against scipy and an ODE solver;
- linear-Gaussian systems: state RMSE against a Kalman filter discretised exactly (expm),
  within 10% on white noise (slow systems at dt = 1, a lightly damped oscillator at 100 Hz),
  better on smooth noise;
- the closed top order of motion: without data the mean follows the model's own flow;
- a 1-D reach: action alone drives a plant with no dynamics of its own to the cause's prior.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import hermite_e
from scipy.integrate import solve_ivp
from scipy.linalg import expm, solve_discrete_lyapunov

from shared.aif.continuous import (
    GeneralizedFilter,
    PhiCache,
    expm_small,
    forced_increment,
    local_linear_step,
    phi_matrices,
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


def simulate_white(A, C, Qc, r, T, rng, dt: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The exact discretisation driven by white noise: the Kalman filter's own model."""
    Phi, Qd = discretise(A, Qc, dt)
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


def linear_filter(A, C, Pz, Pw, s, n=3, dt=1.0, closed_motion=False) -> GeneralizedFilter:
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
        dt=dt,
        df_dx=lambda x, v: A,
        df_dv=lambda x, v: np.zeros((nx, 1)),
        dg_dx=lambda x, v: C,
        dg_dv=lambda x, v: np.zeros((ny, 1)),
        closed_motion=closed_motion,
    )


def stationary_rmse(filt: GeneralizedFilter, A, C, Qc, r, dt: float) -> float:
    """The filter's exact stationary state RMSE on the sampled system (no Monte Carlo).

    A linear model makes one step linear in the generalised states and the last n samples,
    x~_k = M x~_(k-1) + sum_j N_j y_(k-j) (the causes stay at eta = 0), read off here one
    step at a time from unit inputs. With x_(k+1) = Phi x_k + w_k, y_k = C x_k + z_k it is
    one linear system in xi_k = [x_k, x~_(k-1), y_(k-1), ..., y_(k-n+1)] driven by [w_k, z_k],
    whose stationary covariance solves P = F P F' + G W G' (inf if it is unstable).
    """
    nx, ny, n = A.shape[0], C.shape[0], filt.n
    m_u, m_h = n * nx, (n - 1) * ny
    cols = np.empty((m_u, m_u + n * ny))
    for k in range(cols.shape[1]):
        unit = np.zeros(cols.shape[1])
        unit[k] = 1.0
        samples = unit[m_u:].reshape(n, ny)
        filt.x, filt.v = unit[:m_u].reshape(n, nx).copy(), np.zeros_like(filt.v)
        filt._hist = [samples[j].copy() for j in range(1, n)]
        filt.step(samples[0].copy())
        cols[:, k] = filt.x.ravel()
    M, N0, Nh = cols[:, :m_u], cols[:, m_u : m_u + ny], cols[:, m_u + ny :]
    Phi, Qd = discretise(A, Qc, dt)
    m = nx + m_u + m_h
    U = np.zeros((m_u, m))  # x~_k = U xi_k + N0 z_k
    U[:, :nx], U[:, nx : nx + m_u], U[:, nx + m_u :] = N0 @ C, M, Nh
    F, G = np.zeros((m, m)), np.zeros((m, nx + ny))
    F[:nx, :nx], G[:nx, :nx] = Phi, np.eye(nx)
    F[nx : nx + m_u], G[nx : nx + m_u, nx:] = U, N0
    if n > 1:  # the newest sample y_k enters the history, the others move down
        F[nx + m_u : nx + m_u + ny, :nx], G[nx + m_u : nx + m_u + ny, nx:] = C, np.eye(ny)
        F[nx + m_u + ny :, nx + m_u : m - ny] = np.eye(m_h - ny)
    if np.max(np.abs(np.linalg.eigvals(F))) >= 1.0:
        return float("inf")
    W = np.zeros((nx + ny, nx + ny))
    W[:nx, :nx], W[nx:, nx:] = Qd, r * np.eye(ny)
    P = solve_discrete_lyapunov(F, G @ W @ G.T)
    E = -U[:nx]  # e_k = x_k - x^_k = E xi_k - N0[:nx] z_k
    E[:, :nx] += np.eye(nx)
    cov = E @ P @ E.T + r * N0[:nx] @ N0[:nx].T
    return float(np.sqrt(np.trace(cov) / nx))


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


def test_phi_matrices_give_the_forced_increment_to_round_off() -> None:
    """sum_j M_j forcing[:, j] against forced_increment's own exponential (which scales
    large forcing down first), relative to the increment's size, on random, stiff,
    nilpotent and zero J with forcing up to 1e8, k = 1..4 polynomial columns; and
    M_0 = (expm(dt J) - I) J^-1 against scipy where J is invertible."""
    rng = np.random.default_rng(11)
    dt = 0.01
    for m in (1, 3, 8, 26):
        stiff = rng.standard_normal((m, m)) * 10.0 - 1e5 * np.eye(m)
        for J in (rng.standard_normal((m, m)) * 30.0, stiff, np.eye(m, k=1), np.zeros((m, m))):
            for k in (1, 2, 3, 4):
                forcing = rng.standard_normal((m, k)) * 10.0 ** rng.uniform(-2, 8, size=k)
                exact = forced_increment(J, forcing, dt)
                cached = phi_matrices(J, dt, k) @ forcing.ravel(order="F")
                scale = np.abs(exact).max()
                assert np.abs(cached - exact).max() <= 1e-12 * scale, (m, k)
            if abs(np.linalg.det(J)) > 1e-6:
                closed = (expm(dt * J) - np.eye(m)) @ np.linalg.inv(J)
                np.testing.assert_allclose(phi_matrices(J, dt, 1), closed, rtol=1e-9, atol=1e-15)


def test_phi_cache_computes_once_per_jacobian_and_step() -> None:
    """Counted: increment computes M at the second sight of (J, dt, k) and reuses it while
    it stays among the last ``size``; a J changed in its last bit, another dt or another k
    is another entry; a J that changes every step never pays for an M."""
    rng = np.random.default_rng(12)
    J, forcing = rng.standard_normal((5, 5)), rng.standard_normal((5, 2))
    cache = PhiCache(size=2)
    for _ in range(10):
        np.testing.assert_allclose(
            cache.increment(J, forcing, 0.1), forced_increment(J, forcing, 0.1), rtol=1e-12
        )
    assert (cache.misses, cache.hits, cache.computed) == (2, 8, 1)
    nudged = J.copy()
    nudged[2, 3] = np.nextafter(nudged[2, 3], np.inf)
    cache.get(nudged, 0.1, 2)  # get computes at once
    cache.get(J, 0.1, 2)  # still there: two entries
    assert (cache.misses, cache.hits, cache.computed) == (3, 9, 2)
    cache.get(J, 0.2, 2)  # another dt: evicts the nudged J, the least recently used
    cache.get(J, 0.1, 3)  # another k: evicts J at dt = 0.1 ...
    cache.get(J, 0.1, 2)  # ... which is computed again
    assert (cache.misses, cache.hits, cache.computed) == (6, 9, 5)
    changing = PhiCache()
    for _ in range(10):
        J = rng.standard_normal((5, 5))
        np.testing.assert_array_equal(
            changing.increment(J, forcing, 0.1), forced_increment(J, forcing, 0.1)
        )
    assert (changing.misses, changing.hits, changing.computed) == (10, 0, 0)


@pytest.mark.parametrize("closed_motion", [False, True])
def test_a_cached_filter_runs_as_the_uncached_one(closed_motion: bool) -> None:
    """300 steps of a filter with two actions (the action's 2 x 2 phi-matrix is cached
    too), its sensory precision switched every 7th step (two entries, both reused): the
    means, actions, free energies and covariances of the cached run equal the run that
    recomputes everything to 1e-9 relative, with 4 phi-matrices instead of 600 exponentials."""
    A, C = CHAIN
    rng = np.random.default_rng(13)
    ys = rng.standard_normal((300, 2))

    def run_with(cache: bool):
        filt = GeneralizedFilter(
            lambda x, v: A @ x + np.array([v[0], 0.0, 0.0]),
            lambda x, v: C @ x,
            3,
            1,
            2,
            Pz=np.exp(4),
            Pw=np.exp(2),
            Pv=np.exp(3),
            eta=np.array([0.5]),
            n=3,
            d=2,
            s=0.5,
            dt=0.1,
            df_dx=lambda x, v: A,
            df_dv=lambda x, v: np.array([[1.0], [0.0], [0.0]]),
            dg_dx=lambda x, v: C,
            dg_dv=lambda x, v: np.zeros((2, 1)),
            dy_da=np.array([[1.0, 0.0], [0.0, 1.0]]),
            closed_motion=closed_motion,
            cache=cache,
        )
        out = []
        for k, y in enumerate(ys):
            filt.set_sensory_precision(np.exp(4) * (1e-2 if k % 7 == 3 else 1.0))
            filt.step(y)
            a = filt.action()
            out.append(np.concatenate([filt.mu, a, [filt.F], filt.cov.ravel()]))
        return np.array(out), filt.phi_cache

    cached, phi = run_with(True)
    plain, unused = run_with(False)
    # Step and action at each of two Pi_y, each seen twice before it is reused.
    assert (phi.misses, phi.hits, phi.computed) == (8, 592, 4)
    assert unused.misses == unused.hits == 0
    scale = np.abs(plain).max(axis=0)
    assert np.all(np.abs(cached - plain) <= 1e-9 * scale)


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


def damped_oscillator(f_n: float, zeta: float) -> tuple[np.ndarray, np.ndarray]:
    """x = [position, velocity], natural frequency f_n (Hz), damping ratio zeta; y = position."""
    w0 = 2 * np.pi * f_n
    return np.array([[0.0, 1.0], [-(w0**2), -2 * zeta * w0]]), np.array([[1.0, 0.0]])


LIGHT = damped_oscillator(1.0, 0.1)
WHITE_CASES = {
    # name: (A, C, Qc, r, dt); Qc the spectral density of w, r the variance of a sample of z.
    "2 states 1 output, dt 1": (*OSCILLATOR, 0.1 * np.eye(2), 0.1, 1.0),
    "3 states 2, dt 1": (*CHAIN, 0.1 * np.eye(3), 0.1, 1.0),
    # Lightly damped, force noise on the velocity only, sampled at 100 Hz.
    "1 Hz zeta 0.1, 100 Hz": (*LIGHT, np.diag([0.0, 1.0]), 0.01, 0.01),
    "2 Hz zeta 0.05, 100 Hz": (*damped_oscillator(2.0, 0.05), np.diag([0.0, 1.0]), 0.01, 0.01),
}


@pytest.mark.parametrize("case", list(WHITE_CASES), ids=list(WHITE_CASES))
def test_white_noise_rmse_within_ten_percent_of_kalman(case: str) -> None:
    """White noise is the Kalman filter's own model (it is optimal there); the filter's
    precisions are hyperparameters of a different (continuous, local) scheme, so they are
    scaled by a small grid, fitted to the filter's exact stationary error and judged on a
    fresh run. At fast sampling they act as the gains of a fixed-gain observer, in narrow
    basins far from the noise's own precisions: a short training run picks among them by
    its noise, the stationary error does not.

    The same grid at every dt, scaling references that keep the fitted factors O(1) as dt
    shrinks: Pi_z = 1 / rho with rho = r dt the spectral density of the sampled noise, and
    Pi_w = 1 / (2 s^2 q), q the largest spectral density in Qc: at fast sampling the state
    precisions act through the order-1 motion errors, of precision R_11 Pi_w = 2 s^2 Pi_w.
    The top order of motion is closed with the model (closed_motion). SPM's truncated D on
    this grid: 1.8 to 2 x the Kalman filter's RMSE at 100 Hz (1.13 x at the best precisions
    an optimiser finds for the 1 Hz oscillator); at dt = 1 both are within 4 %.
    """
    A, C, Qc, r, dt = WHITE_CASES[case]
    s = dt / 2  # white at the sampling interval
    pz, pw = 1.0 / (r * dt), 1.0 / (2 * s * s * float(np.max(np.diag(Qc))))

    def make(scale_w: float, scale_z: float) -> GeneralizedFilter:
        return linear_filter(A, C, scale_z * pz, scale_w * pw, s, dt=dt, closed_motion=True)

    grid = [(4.0**i, 4.0**j) for i in range(-1, 4) for j in range(-1, 4)]
    best = min(grid, key=lambda wz: stationary_rmse(make(*wz), A, C, Qc, r, dt))
    rng = np.random.default_rng(6)
    xs, ys = simulate_white(A, C, Qc, r, 3000, rng, dt)
    Phi, Qd = discretise(A, Qc, dt)
    ours = rmse(run(make(*best), ys), xs, burn=300)
    reference = rmse(kalman(ys, Phi, Qd, C, r * np.eye(C.shape[0])), xs, burn=300)
    assert ours <= 1.10 * reference, (ours, reference, best)


def test_stationary_rmse_matches_a_long_run() -> None:
    """The exact stationary error the white-noise test fits with, against Monte Carlo."""
    A, C, Qc, r, dt = WHITE_CASES["2 states 1 output, dt 1"]
    filt = linear_filter(A, C, 4.0 / r, 4.0 / np.diag(discretise(A, Qc, dt)[1]), 0.5)
    exact = stationary_rmse(filt, A, C, Qc, r, dt)
    xs, ys = simulate_white(A, C, Qc, r, 5000, np.random.default_rng(9), dt)
    fresh = linear_filter(A, C, 4.0 / r, 4.0 / np.diag(discretise(A, Qc, dt)[1]), 0.5)
    assert rmse(run(fresh, ys), xs) == pytest.approx(exact, rel=0.05)


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_closed_motion_follows_the_model_without_data(n: int) -> None:
    """No sensory precision, a start on the model's own path x~ = [x, A x, A^2 x, ...]: with
    the closed top order the mean stays on the path, x(t) = expm(A t) x(0), at any state
    precision (F is flat along the path and D~ moves along it). SPM's truncated D leaves
    the 100 Hz oscillator's path within a period (x^(n-1) stands still). A cause with
    orders to n (d = n) enters the closure through f_v v^(n-1)."""
    A, C = LIGHT
    dt, x0 = 0.01, np.array([1.0, 0.0])
    path = np.stack([np.linalg.matrix_power(A, i) @ x0 for i in range(n)])
    for Pw in (1.0, 1e6):
        ends = {}
        for closed in (False, True):
            filt = linear_filter(A, C, 0.0, Pw, dt / 2, n=n, dt=dt, closed_motion=closed)
            filt.x = path.copy()
            for _ in range(100):
                ends[closed] = filt.step(np.zeros(1))
        np.testing.assert_allclose(ends[True], expm(A) @ x0, atol=1e-6)
        if n > 1:
            assert np.linalg.norm(ends[False] - expm(A) @ x0) > 0.1
    # x' = k (v - x) with the cause held by its prior at eta = 0.5, to order d = n.
    k, eta, x_start = 3.0, 0.5, 2.0
    filt = GeneralizedFilter(
        lambda x, v: k * (v - x),
        lambda x, v: x,
        1,
        1,
        1,
        Pz=0.0,
        Pw=1.0,
        Pv=1e6,
        eta=np.array([eta]),
        n=n,
        d=n,
        s=dt / 2,
        dt=dt,
        closed_motion=True,
    )
    # On the path: x^(i) = (x - eta) (-k)^i for i >= 1.
    filt.x = np.array([[x_start if i == 0 else (x_start - eta) * (-k) ** i] for i in range(n)])
    for _ in range(100):
        est = filt.step(np.zeros(1))
    assert est[0] == pytest.approx(eta + (x_start - eta) * np.exp(-k * 1.0), abs=1e-6)


@pytest.mark.parametrize("closed_motion", [False, True], ids=["SPM's D", "closed motion"])
def test_smooth_noise_rmse_beats_kalman(closed_motion: bool) -> None:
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
    filt = linear_filter(A, C, 1 / sz**2, 1 / sw**2, s, closed_motion=closed_motion)
    ours = rmse(run(filt, test[1]), test[0])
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
