"""Level 3's generative model and GameBelief: Jacobians, tracking the real world, control.

Figures are printed (run with -s to see them); the bounds asserted are stated beside each.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.physics.core import PhysicsCore
from services.proprio.ball import BallEmbedding
from services.proprio.filter import GameBelief
from services.proprio.model import BVY, BY, NV, NX, GameModel
from shared import world
from shared.aif.continuous import numerical_jacobian
from shared.config import load_config
from shared.messages import PhysicsEvent

DT = 0.01  # level 3's rate, 100 Hz, as physics/state
SPEED = 0.8  # m/s, the paddle speed limit of configs/default.toml
NOISE = 0.002  # m, oracle noise per axis on the ball position


# --- (1) Jacobians ------------------------------------------------------------------------


@pytest.mark.parametrize("by", [0.0, 0.5, -0.74])
def test_jacobians_match_finite_differences(by: float) -> None:
    m = GameModel()
    rng = np.random.default_rng(int(abs(by) * 1000))
    x = rng.normal(0.0, 0.5, NX)
    x[BY] = by
    v = rng.normal(0.0, 0.3, NV)
    for analytic, fun, wrt in (
        (m.df_dx, m.f, 0),
        (m.df_dv, m.f, 1),
        (m.dg_dx, m.g, 0),
        (m.dg_dv, m.g, 1),
    ):
        numeric = numerical_jacobian(fun, x, v, wrt, h=1e-7)
        np.testing.assert_allclose(analytic(x, v), numeric, rtol=1e-5, atol=1e-4)


def test_reflect_mirrors_the_generalised_ball_state_at_a_wall() -> None:
    """Past a wall moving out: by mirrored about h, every order of by and bvy negated;
    inside the field, or already moving in, nothing changes."""
    m = GameModel()
    x = np.arange(3 * NX, dtype=float).reshape(3, NX) * 0.01
    x[0, BY], x[0, BVY] = world.BALL_HALF_Y + 0.01, 1.2
    before = x.copy()
    assert m.reflect(x)
    assert x[0, BY] == pytest.approx(world.BALL_HALF_Y - 0.01)
    np.testing.assert_array_equal(x[1:, BY], -before[1:, BY])
    np.testing.assert_array_equal(x[:, BVY], -before[:, BVY])
    others = [i for i in range(NX) if i not in (BY, BVY)]
    np.testing.assert_array_equal(x[:, others], before[:, others])
    assert not m.reflect(x)  # now moving in: left alone
    x[0, BY], x[0, BVY] = -0.3, -1.0
    assert not m.reflect(x)
    x[0, BY] = -world.BALL_HALF_Y - 0.02
    assert m.reflect(x) and x[0, BY] == pytest.approx(-world.BALL_HALF_Y + 0.02)
    assert x[0, BVY] == 1.0


# --- (2) tracking the real world ------------------------------------------------------------


@pytest.fixture(scope="module")
def trajectory() -> tuple[np.ndarray, list[tuple[float, str]]]:
    """8 s of physics at 100 Hz, no agent command: rows [t, ball x y vx vy, paddle y, in_play]."""
    core = PhysicsCore(load_config())
    rows, events = [], []
    for k in range(1, 801):
        out = core.tick(k * DT)
        st = out[0][1]
        rows.append([st.t, *st.ball, st.player[1], float(st.in_play)])
        events += [(float(m.t), m.kind) for _, m in out if isinstance(m, PhysicsEvent)]
    return np.array(rows), events


def _track(rows: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Run the embedding and GameBelief on noisy oracle evidence as ProprioCore does (the
    rally's rest and serve from in_play); return |position error|, |velocity error|."""
    rng = np.random.default_rng(seed)
    cfg = load_config()
    ball = BallEmbedding(cfg.physics, q=cfg.proprio.ball_q)
    gb = GameBelief(SPEED, dt=DT)
    err = np.empty((len(rows), 4))
    in_play = False
    for i, r in enumerate(rows):
        if r[6] and not in_play:
            ball.launch(r[0], 1)
        elif not r[6] and (in_play or i == 0):
            ball.rest_at_centre(r[0])
        in_play = bool(r[6])
        ball.predict(r[0], r[5])
        ball.update(r[1:3] + rng.normal(0.0, NOISE, 2), np.eye(2) * NOISE**2, r[0])
        belief = gb.step(r[5], ball.m, ball.P, y_star=r[5], t=r[0])
        err[i] = belief.mean[:4] - r[1:5]  # bx, by, bvx, bvy
    return np.hypot(err[:, 0], err[:, 1]), np.hypot(err[:, 2], err[:, 3])


def test_filter_tracks_ball_of_real_physics(trajectory) -> None:
    """RMSE in play under 5 mm (noise 2 mm per axis, 2.8 mm in the plane); wall and hit
    recovery: from 50 ms before each event on, the error is back under 8 mm for good
    within 30 ms of the event. The believed velocity (the filter's bvx, bvy, which follow
    the embedding's through Pi_w) is within 0.2 m/s of the truth within 0.15 s of a serve,
    bounce or hit."""
    rows, events = trajectory
    kinds = {k for _, k in events}
    assert {"serve", "wall", "hit", "point"} <= kinds, "the recording should hold each event"
    err, verr = _track(rows)
    in_play = rows[:, 6] > 0
    rmse = float(np.sqrt(np.mean(err[in_play] ** 2)))
    t = rows[:, 0]
    recoveries = []
    for te, kind in events:
        if kind not in ("wall", "hit"):
            continue
        window = (t >= te - 0.05) & (t < te + 0.3) & in_play
        late = np.flatnonzero(window & (err >= 0.008))
        recoveries.append(max(0.0, round(float(t[late[-1]] - te + DT), 3)) if late.size else 0.0)
    velocity_recoveries = []  # the believed velocity within 0.2 m/s of the truth again
    for te, kind in events:
        if kind in ("serve", "wall", "hit"):
            bad = np.flatnonzero((t >= te) & (t < te + 0.4) & in_play & (verr >= 0.2))
            velocity_recoveries.append(round(float(t[bad[-1]] - te + DT), 3) if bad.size else 0.0)
    peak = float(err[in_play].max())
    print(f"\nball RMSE {rmse * 1e3:.2f} mm, peak {peak * 1e3:.1f} mm, recoveries {recoveries} s")
    print(f"velocity recoveries (serve, wall, hit) {velocity_recoveries} s")
    assert rmse < 0.005
    assert max(recoveries) <= 0.03
    assert max(velocity_recoveries) <= 0.15


# --- (3) active inference control of a paddle plant ------------------------------------------


def _drive(y_star, seconds: float, y0: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plant x' = a (integrated here), a from GameBelief only; returns t, y*, y."""
    gb = GameBelief(SPEED, dt=DT)
    y, ts, targets, ys = y0, [], [], []
    for k in range(round(seconds / DT)):
        t = k * DT
        target = float(y_star(t))
        a = gb.step(y, np.zeros(4), np.eye(4), target, t=t).action
        assert abs(a) <= SPEED + 1e-12
        y += a * DT
        ts.append(t + DT)
        targets.append(target)
        ys.append(y)
    return np.array(ts), np.array(targets), np.array(ys)


def test_action_brings_paddle_to_fixed_target_and_holds() -> None:
    """From 0 to y* = 0.3 (0.375 s at the speed limit): within 5 mm by 0.6 s, then held
    there (every sample within 5 mm) for the following 2.4 s."""
    t, _, y = _drive(lambda _t: 0.3, 3.0)
    off = np.abs(y - 0.3)
    settle = float(t[np.flatnonzero(off >= 0.005)[-1] + 1])
    print(f"\nsettling time (5 mm) {settle:.2f} s, final error {off[-1] * 1e3:.2f} mm")
    assert settle <= 0.6
    assert off[t > 0.6].max() < 0.005


def test_action_follows_moving_target_with_bounded_lag() -> None:
    """y* = 0.3 sin(2 pi 0.25 t) (peak 0.47 m/s, within the limit): after 1 s the lag (the
    best-aligning delay) is under 0.15 s and the error under 6 cm (lag times speed)."""
    t, target, y = _drive(lambda s: 0.3 * np.sin(2 * np.pi * 0.25 * s), 6.0)
    steady = t > 1.0
    lags = np.arange(0, 40)
    mismatch = [
        np.mean((y[steady][k:] - target[steady][: len(target[steady]) - k]) ** 2) for k in lags
    ]
    lag = float(lags[int(np.argmin(mismatch))] * DT)
    worst = float(np.abs(y - target)[steady].max())
    print(f"\nlag {lag:.2f} s, worst error {worst * 1e3:.1f} mm")
    assert lag < 0.15
    assert worst < 0.06


# --- (4) the ball as given, a missing body sense ------------------------------------------------


def test_the_belief_takes_the_embedding_and_reports_its_covariance() -> None:
    """Given the embedding's (m, P) each step, the believed ball follows m (within 1 mm
    after 0.2 s of a ball at 1.5 m/s) and the published ball covariance is P itself (the
    filter's own curvature would echo only the sensing floor)."""
    gb = GameBelief(SPEED, dt=DT)
    P = np.diag([4e-4, 9e-4, 0.04, 0.09])
    for k in range(1, 21):
        m = np.array([0.2 - 1.5 * k * DT, 0.1 + 0.5 * k * DT, -1.5, 0.5])
        b = gb.step(0.0, m, P, 0.0, t=k * DT)
    assert np.abs(b.mean[:2] - m[:2]).max() < 1e-3
    assert b.cov[:4, :4] == pytest.approx(P) and np.all(b.cov[:4, 4:] == 0)


def test_a_missing_paddle_sense_stops_the_paddle_and_the_move_resumes() -> None:
    """NaN paddle senses for 0.5 s in the middle of a move to y* = 0.3: every belief
    finite, no command while the paddle is not felt (the reflex would hold its last one
    and run the paddle into its stop: it once did), and 0.8 s after the sense returns the
    paddle is within 5 mm of y*."""
    gb = GameBelief(SPEED, dt=DT)
    y = 0.0
    for k in range(160):
        sensed = math.nan if 30 <= k < 80 else y
        b = gb.step(sensed, np.zeros(4), np.eye(4), 0.3, t=k * DT)
        assert np.isfinite(b.mean).all() and abs(b.action) <= SPEED + 1e-12
        if not math.isfinite(sensed):
            assert b.action == 0.0
        y += b.action * DT
    assert abs(y - 0.3) < 0.005
