"""Level 3's compiled ball kernels (services/proprio/ballistics.py) against the matrix
formulas they expand, computed by numpy: the flight, a reflection, the Kalman update and
its innovation, the normal's cumulative; and the wrappers in ball.py on inputs of any
layout."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.special import ndtr

from services.proprio import ballistics
from services.proprio.ball import Rules, crossing, crossing_horizon, propagate
from shared.config import Config


def random_belief(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    m = rng.normal(size=4)
    L = rng.normal(size=(4, 4))
    return m, L @ L.T + 0.1 * np.eye(4)


@pytest.mark.parametrize("seed", range(5))
def test_flight_is_F_P_F_plus_Q(seed: int) -> None:
    """m' = F m, P' = F P F' + Q(tau), F = [[I, tau I], [0, I]]."""
    rng = np.random.default_rng(seed)
    m, P = random_belief(rng)
    tau, q = rng.uniform(0.0, 2.0), rng.uniform(0.0, 3.0)
    F = np.eye(4)
    F[0, 2] = F[1, 3] = tau
    a, b, c = q * tau**3 / 3, q * tau**2 / 2, q * tau
    Q = np.kron([[a, b], [b, c]], np.eye(2))
    got_m, got_P = ballistics.flight(m, P, tau, q)
    np.testing.assert_allclose(got_m, F @ m, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(got_P, F @ P @ F.T + Q, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("axis", [0, 1])
def test_mirror_is_J_P_J(axis: int) -> None:
    """Position mirrored at the line, velocity times -d; P -> J P J, J = diag(1, ..., -1 at
    the position's axis, -d at its velocity's)."""
    m, P = random_belief(np.random.default_rng(axis))
    line, damp = 0.3, 0.8
    J = np.ones(4)
    J[axis], J[axis + 2] = -1.0, -damp
    want_m = m.copy()
    want_m[axis] = 2 * line - m[axis]
    want_m[axis + 2] = -damp * m[axis + 2]
    got_m, got_P = ballistics.mirror(m, P, axis, line, damp)
    np.testing.assert_allclose(got_m, want_m, rtol=1e-15)
    np.testing.assert_allclose(got_P, np.diag(J) @ P @ np.diag(J), rtol=1e-15)
    assert not np.shares_memory(got_m, m) and not np.shares_memory(got_P, P)


@pytest.mark.parametrize("seed", range(5))
def test_kalman_is_the_joseph_update(seed: int) -> None:
    """K = P H' S^-1; m + K nu, (I - K H) P (I - K H)' + K R K'; and the innovation's
    nu' S^-1 nu and ln det S, H = [I, 0]."""
    rng = np.random.default_rng(seed)
    m, P = random_belief(rng)
    z = rng.normal(size=2)
    L = rng.normal(size=(2, 2))
    R = L @ L.T + 0.01 * np.eye(2)
    H = np.eye(2, 4)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    A = np.eye(4) - K @ H
    nu = z - H @ m
    got_m, got_P = ballistics.kalman(m, P, z, R)
    np.testing.assert_allclose(got_m, m + K @ nu, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(got_P, A @ P @ A.T + K @ R @ K.T, rtol=1e-11, atol=1e-12)
    d2, log_det = ballistics.innovation(m, P, z, R)
    assert d2 == pytest.approx(float(nu @ np.linalg.solve(S, nu)), rel=1e-11)
    assert log_det == pytest.approx(np.linalg.slogdet(S)[1], rel=1e-11, abs=1e-12)


@pytest.mark.parametrize("x", [-40.0, -8.0, -2.0, -0.7, -1e-3, 0.0, 0.3, 0.71, 3.0, 9.0])
def test_ndtr_is_scipys(x: float) -> None:
    """Phi(x) to 1e-13 (libm's erfc against cephes' in the far tail)."""
    assert ballistics.ndtr(x) == pytest.approx(float(ndtr(x)), rel=1e-13, abs=1e-300)


def test_the_wrappers_take_any_layout(cfg: Config) -> None:
    """A read-only, Fortran-ordered or integer belief gives the kernels' answer on its
    float64 C-ordered copy (never an error, never a different number)."""
    rules = Rules.of(cfg.physics)
    m = np.array([0.4, 0.1, -1.5, 0.6])
    P = np.diag([1e-3, 2e-3, 0.05, 0.04])
    want = propagate(m, P, 0.8, 1.0, rules, 0.0, 0.04, 0.01)
    frozen_m, fortran_P = m.copy(), np.asfortranarray(P)
    frozen_m.flags.writeable = False
    got = propagate(frozen_m, fortran_P, 0.8, 1.0, rules, 0.0, 0.04, 0.01)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    assert got[2:] == want[2:]
    horizon = crossing_horizon(cfg.physics)
    assert crossing(m, P, 1.0, rules, 0.04, horizon) == crossing(
        frozen_m, fortran_P, 1.0, rules, 0.04, horizon
    )
    at_rest = propagate(np.zeros(4, dtype=int), np.eye(4, dtype=int), 0.1, 0.0, rules, 0.0, 0.0)
    np.testing.assert_array_equal(at_rest[0], np.zeros(4))
    want_P = np.eye(4)
    want_P[0, 2] = want_P[2, 0] = want_P[1, 3] = want_P[3, 1] = 0.1
    want_P[0, 0] = want_P[1, 1] = 1.01
    np.testing.assert_allclose(at_rest[1], want_P, rtol=1e-15)


def test_the_rules_vector_names_every_field(cfg: Config) -> None:
    """Rules.vector holds RULE_FIELDS in order; player_returns None -> -1, flags 0 / 1."""
    rules = Rules.of(cfg.physics)
    vector = rules.vector
    assert len(vector) == len(ballistics.RULE_FIELDS)
    assert vector[ballistics.WALL_H] == rules.wall_h
    assert vector[ballistics.PLAYER_RETURNS] == -1.0
    assert vector[ballistics.OPPONENT_RETURNS] == 1.0
    assert not vector.flags.writeable
    missed = replace(rules, player_returns=False, opponent_deflects=True).vector
    assert missed[ballistics.PLAYER_RETURNS] == 0.0
    assert missed[ballistics.OPPONENT_DEFLECTS] == 1.0
    assert math.isclose(missed[ballistics.REACH], rules.reach)


def test_warm_compiles_every_kernel() -> None:
    """Every kernel of the module has a compiled signature after warm (the image's build
    step), so no service compiles at its start."""
    kernels = [v for v in vars(ballistics).values() if isinstance(v, ballistics.Dispatcher)]
    assert ballistics.warm() == len(kernels) >= 9
    assert all(kernel.signatures for kernel in kernels)


def test_a_match_meets_only_the_warmed_signatures(cfg: Config) -> None:
    """After warm, a short lockstep match from vision (sightings out of read-only
    message arrays, findings, touches, the eye's and level 3's filters) calls every
    kernel (the ball's, the filter's, the pyramid's) with the types warm compiled:
    nothing is compiled mid-match, where a compilation stalls a level for seconds."""
    from aifpong.bench.lockstep import realtime_factor
    from shared.aif import gf_kernels
    from shared.vision import wavelets

    modules = (ballistics, gf_kernels, wavelets)
    for module in modules:
        module.warm()
    kernels = {
        f"{module.__name__}.{name}": kernel
        for module in modules
        for name, kernel in vars(module).items()
        if isinstance(kernel, ballistics.Dispatcher)
    }
    assert {"shared.aif.gf_kernels.cached_step", "shared.vision.wavelets._haar_level"} <= set(
        kernels
    )
    before = {name: list(kernel.signatures) for name, kernel in kernels.items()}
    assert realtime_factor(cfg, "fovea", 3.0) > 0
    after = {name: list(kernel.signatures) for name, kernel in kernels.items()}
    assert after == before
