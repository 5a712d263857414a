"""services.proprio.opponent: level 3's belief about the opponent's paddle, against the world's
own opponent policy (services.physics.core.opponent_velocity) run as a plain simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.physics.core import opponent_velocity
from services.proprio.opponent import OpponentTrack
from shared import world
from shared.config import Config, load_config

DT = 0.01


@pytest.fixture(scope="module")
def cfg() -> Config:
    return load_config()


def track(cfg: Config, q: float = 0.05) -> OpponentTrack:
    o = cfg.opponent
    return OpponentTrack(world.PADDLE_HALF_Y, o.speed, o.gain, o.reaction_s, o.noise_m, q)


def ball_y(t: float) -> float:
    """A ball drifting across the table at 0.3 m/s, toward the opponent (vx > 0)."""
    return -0.4 + 0.3 * t


def run_world(cfg: Config, aim: float, seconds: float, sightings_every: int | None):
    """The opponent as the world moves it (its policy, stepped at DT from y = 0), the
    track fed the true ball and, every ``sightings_every`` steps, the paddle's y with 5 mm
    noise. Returns (truths, means, sds) per step and the track."""
    rng = np.random.default_rng(7)
    o = cfg.opponent
    lag = round(o.reaction_s / DT)
    tr = track(cfg)
    oy, truths, means, sds = 0.0, [], [], []
    for k in range(1, round(seconds / DT) + 1):
        t = k * DT
        seen = ball_y(max(t - lag * DT, 0.0))
        oy += DT * opponent_velocity(seen, aim, oy, o)
        tr.predict(t, ball_y(t), 1.0)
        if sightings_every and k % sightings_every == 0:
            tr.update(oy + rng.normal(0.0, 0.005), 0.005**2, t)
        truths.append(oy), means.append(tr.y), sds.append(math.sqrt(tr.var))
    return np.array(truths), np.array(means), np.array(sds), tr


def test_unseen_it_follows_the_ball_by_its_policy(cfg: Config) -> None:
    """No sightings, aim 0: after 1.5 s the believed paddle is where the world's is within
    2 cm (its policy run on the ball), its sd at least the aim's (it cannot know the aim)."""
    truths, means, sds, _ = run_world(cfg, 0.0, 1.5, None)
    assert abs(means[-1] - truths[-1]) < 0.02
    assert sds[-1] >= cfg.opponent.noise_m


def test_sightings_pin_its_place_and_its_aim(cfg: Config) -> None:
    """Aim 0.12 m and a sighting every 40 ms: over the last second its y within 1 cm of
    the world's (RMS) and its errors calibrated (|e| < 3 sd on 99 % of steps), and the aim
    learnt to within 2 cm (the paddle against the ball tells it)."""
    truths, means, sds, tr = run_world(cfg, 0.12, 2.0, 4)
    last = slice(-100, None)
    e = means[last] - truths[last]
    print(f"\nRMS {np.sqrt(np.mean(e**2)):.4f} m, aim {tr.m[1]:.3f} (0.12), sd {sds[-1]:.4f}")
    assert np.sqrt(np.mean(e**2)) < 0.01
    assert np.mean(np.abs(e) < 3 * sds[last]) >= 0.99
    assert tr.m[1] == pytest.approx(0.12, abs=0.02)


def test_a_sighting_is_the_kalman_update_of_its_place(cfg: Config) -> None:
    """A sighting at the belief's own time is the exact Kalman update with H = [1, 0]:
    m += P H' (z - m_0) / (P_00 + r), P -= P H' H P / (P_00 + r)."""
    tr = track(cfg)
    tr.predict(0.0, 0.1, 1.0)
    tr.predict(0.3, 0.1, 1.0)
    m, P = tr.m.copy(), tr.P.copy()
    tr.update(0.25, 1e-4, tr.t)
    S = P[0, 0] + 1e-4
    np.testing.assert_allclose(tr.m, m + P[:, 0] * (0.25 - m[0]) / S, atol=1e-12)
    np.testing.assert_allclose(tr.P, P - np.outer(P[:, 0], P[0, :]) / S, atol=1e-12)


def test_a_new_approach_draws_a_new_aim(cfg: Config) -> None:
    """The aim learnt on one approach is forgotten when the ball, seen a reaction time
    ago, turns toward the opponent again: its mean 0, its variance the aim's, and it is
    counted."""
    tr = track(cfg)
    for k in range(1, 50):
        tr.predict(k * DT, 0.2, 1.0)
        tr.update(0.3, 1e-6, k * DT)
    assert tr.m[1] > 0.05 and tr.approaches == 1
    for k in range(50, 80):
        tr.predict(k * DT, 0.2, -1.0)  # going away
    for k in range(80, 100):
        tr.predict(k * DT, 0.2, 1.0)  # coming back
    assert tr.approaches == 2 and tr.m[1] == 0.0
    assert tr.P[1, 1] == pytest.approx(cfg.opponent.noise_m**2)


def test_bad_sightings_are_ignored_and_bad_settings_refused(cfg: Config) -> None:
    tr = track(cfg)
    tr.predict(0.0, 0.0, 1.0)
    before = (tr.m.copy(), tr.P.copy())
    for z, r in ((math.nan, 1e-4), (0.1, math.inf), (0.1, 0.0), (0.1, -1.0)):
        tr.update(z, r, 0.0)
    assert np.array_equal(tr.m, before[0]) and np.array_equal(tr.P, before[1])
    assert tr.sightings == 0
    tr.update(5.0, 1e-6, 0.0)  # off its travel: kept on it
    assert tr.y == pytest.approx(world.PADDLE_HALF_Y)
    with pytest.raises(ValueError, match="positive"):
        OpponentTrack(0.6, 0.0, 10.0, 0.1, 0.15, 0.05)
    with pytest.raises(ValueError, match=">= 0"):
        OpponentTrack(0.6, 0.8, 10.0, -0.1, 0.15, 0.05)


@pytest.mark.parametrize("gap_mean", [0.0, 0.05, -0.2, 0.4])
def test_the_policy_is_linearised_over_the_gap_s_spread(cfg: Config, gap_mean: float) -> None:
    """E[clip(K g, -v_max, v_max)] and its slope over g ~ N(mu, s^2) against 400,000 draws
    (the slope as the mean's derivative in mu, by finite differences of the draws'
    mean): each within 1 % of v_max (or of K)."""
    o = cfg.opponent
    tr = track(cfg)
    tr.predict(0.0, 0.0, 1.0)
    tr.m[:] = (-gap_mean, 0.0)  # the ball seen at 0: gap = 0 + a - oy = gap_mean
    s = math.sqrt(tr.P[0, 0] + tr.P[1, 1] - 2 * tr.P[0, 1])
    v, slope = tr._policy(0.0)
    g = np.random.default_rng(3).normal(0.0, s, 400_000)

    def mean_v(mu: float) -> float:
        return float(np.mean(np.clip(o.gain * (mu + g), -o.speed, o.speed)))

    assert v == pytest.approx(mean_v(gap_mean), abs=0.01 * o.speed)
    h = 1e-3
    fd = (mean_v(gap_mean + h) - mean_v(gap_mean - h)) / (2 * h)
    assert slope == pytest.approx(fd, abs=0.01 * o.gain)
