"""Level 3's generative model and GameBelief: Jacobians, tracking the real world, control.

Figures are printed (run with -s to see them); the bounds asserted are stated beside each.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.physics.core import PhysicsCore
from services.proprio.filter import GameBelief
from services.proprio.model import BVY, BX, BY, NV, NX, PY, GameModel
from shared import world
from shared.aif.continuous import numerical_jacobian
from shared.config import load_config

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
        events += [(float(msg.t), msg.kind) for _, msg in out[1:]]
    return np.array(rows), events


def _track(rows: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Run GameBelief on noisy oracle evidence; return |position error|, |velocity error|."""
    rng = np.random.default_rng(seed)
    x0 = np.zeros(NX)
    x0[BX], x0[BY], x0[PY] = rows[0, 1], rows[0, 2], rows[0, 5]
    gb = GameBelief(SPEED, dt=DT, x0=x0)
    err = np.empty((len(rows), 4))
    for i, r in enumerate(rows):
        belief = gb.step(r[5], r[1:3] + rng.normal(0.0, NOISE, 2), y_star=r[5], t=r[0])
        err[i] = belief.mean[:4] - r[1:5]  # bx, by, bvx, bvy
    return np.hypot(err[:, 0], err[:, 1]), np.hypot(err[:, 2], err[:, 3])


def test_filter_tracks_ball_of_real_physics(trajectory) -> None:
    """RMSE in play under 5 mm (noise 2 mm per axis, 2.8 mm in the plane: at these
    precisions the belief follows the samples rather than smoothing them); wall and hit
    recovery: from 50 ms before each event on, the error is back under 8 mm for good
    within 30 ms of the event (the physics stamps a wall event when vy has turned, while
    the belief mirrors when it crosses the wall line: the spike comes a tick before). The
    believed velocity is within 0.2 m/s of the truth within 0.15 s of a serve, bounce or hit
    (a serve or hit changes it by up to 4 m/s, which the flow does not foresee)."""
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
        a = gb.step(y, np.array([0.0, 0.0]), target, t=t).action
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


# --- (4) missing and NaN evidence --------------------------------------------------------------


def test_missing_and_nan_evidence_widen_belief_and_keep_action_bounded() -> None:
    """A ball at (vx, vy) = (-1.2, 0.9) m/s, seen for 1 s, then absent for 0.5 s and NaN for
    0.5 s, then seen again. Blind: the ball's position variance grows all through the gap
    and is over 100 times the seen one 0.5 s in, |a| stays within the limit and the paddle
    (tracking the believed ball y) in the field; seen again: the error is back under 1 cm
    within 0.1 s."""
    rng = np.random.default_rng(3)
    gb = GameBelief(SPEED, dt=DT, x0=np.array([0.6, -0.3, 0, 0, 0, 0, 0, 0], dtype=float))
    m = GameModel()
    truth = np.array([0.6, -0.3, -1.2, 0.9, 0, 0, 0, 0], dtype=float)
    paddle, var_seen, var_blind, errs = 0.0, [], [], []
    for k in range(250):
        truth = truth + DT * m.f(truth, np.zeros(NV))  # exact: the ball's flow is linear
        m.reflect(truth[None])  # and its walls specular
        blind = 100 <= k < 200
        evidence = truth[[BX, BY]] + rng.normal(0.0, NOISE, 2)
        if blind:
            evidence = None if k < 150 else np.array([np.nan, 0.1])
        target = float(np.clip(gb.gf.x[0, BY], -0.6, 0.6))  # the tracking fallback for y*
        b = gb.step(paddle, evidence, target)
        assert abs(b.action) <= SPEED + 1e-12 and np.isfinite(b.action)
        assert np.all(np.isfinite(b.mean)) and np.all(np.isfinite(b.cov))
        assert b.ball_seen is not blind
        paddle += b.action * DT
        assert abs(paddle) < 0.75
        (var_blind if blind else var_seen).append(b.cov[BX, BX])
        errs.append(np.hypot(*(b.mean[[BX, BY]] - truth[[BX, BY]])))
    ratio = float(var_blind[49] / np.max(var_seen[:100]))  # 0.5 s into the gap
    recovered = float(np.max(errs[210:]))
    print(
        f"\nblind/seen variance at 0.5 s {ratio:.3g}, at 1 s "
        f"{var_blind[-1] / np.max(var_seen[:100]):.3g}, blind drift max "
        f"{np.max(errs[100:200]) * 1e3:.1f} mm, error from 0.1 s after evidence returns "
        f"<= {recovered * 1e3:.2f} mm"
    )
    assert np.all(np.diff(var_blind) > 0.0), "the belief widens all through the gap"
    assert ratio > 100
    assert recovered < 0.01
    assert abs(gb.gf.x[0, BVY]) < 2.0


def test_evidence_precision_weighs_an_outlier() -> None:
    """The same 10 cm outlier moves the belief less the lower its stated precision: by
    more than 9 cm at the default (one step of the filter all but follows a precise
    sample), under 1 cm at 10 / m^2."""
    moved = []
    for precision in (None, 1e2, 1e1):
        gb = GameBelief(SPEED, dt=DT)
        for _ in range(50):
            gb.step(0.0, np.array([0.0, 0.0]), 0.0, ball_precision=precision)
        b = gb.step(0.0, np.array([0.0, 0.1]), 0.0, ball_precision=precision)
        moved.append(abs(float(b.mean[BY])))
    print(f"\noutlier pull (default, 1e2, 1e1): {[round(m * 1e3, 1) for m in moved]} mm")
    assert moved[0] > 0.09 and moved[0] > moved[1] > moved[2]
    assert moved[2] < 0.01
