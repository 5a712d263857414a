"""Baseline players: the intercept prediction (exact folding, and against MuJoCo), the
policies' limits, and the core's stamping."""

from __future__ import annotations

import math
import threading
import time

import mujoco
import numpy as np
import pytest
from conftest import make_state  # tests/ is on sys.path (rootdir conftest)

from services.baseline import node as baseline_node
from services.baseline.core import (
    BaselineCore,
    RandomPolicy,
    crossing_y,
    intercept_target,
    player_line_x,
    tracker_velocity,
)
from services.physics import node as physics_node
from shared import world
from shared.bus import connected_bus
from shared.messages import PaddleCmd, PhysicsState
from shared.service import Subscription

H = world.BALL_HALF_Y  # 0.725: the ball centre's band between the walls


def state(ball, player_y=0.0, t=1.25) -> PhysicsState:
    return make_state(t, tuple(ball), player_y=player_y)


# --- folding and the crossing point -----------------------------------------------------------


def test_fold_is_identity_inside_and_mirrors_outside():
    for y in (-H, -0.3, 0.0, 0.4, H):
        assert world.fold(y, H) == pytest.approx(y, abs=1e-12)
    assert world.fold(H + 0.1, H) == pytest.approx(H - 0.1)  # one bounce off the top wall
    assert world.fold(-H - 0.2, H) == pytest.approx(-H + 0.2)  # one bounce off the bottom wall
    assert world.fold(H + 2 * H + 0.1, H) == pytest.approx(-H + 0.1)  # top, then bottom
    assert world.fold(y := 0.3 + 4 * H, H) == pytest.approx(0.3) and y > 0  # a full period


def test_crossing_with_no_bounce():
    line = player_line_x(-1.3)
    assert line == pytest.approx(-1.3 + world.PADDLE_HALF_THICKNESS + world.BALL_RADIUS)
    # From x = 0 at vx = -1: tau = 1.255 s, y = 0.1 + 0.2 * 1.255.
    assert crossing_y(0.0, 0.1, -1.0, 0.2, line) == pytest.approx(0.1 + 0.2 * 1.255)


def test_crossing_with_one_bounce():
    # y runs 0.5 -> 0.725 (top wall) and back: 0.5 + 0.5 * 1.255 = 1.1275 unfolded.
    assert crossing_y(0.0, 0.5, -1.0, 0.5, -1.255) == pytest.approx(H - (1.1275 - H))


def test_crossing_with_two_bounces():
    # Unfolded travel to y = H + 2H + 0.1: off the top, across to the bottom, up 0.1.
    vy = (3 * H + 0.1) / 1.255
    assert crossing_y(0.0, 0.0, -1.0, vy, -1.255) == pytest.approx(-H + 0.1)
    assert crossing_y(0.0, 0.0, -1.0, -vy, -1.255) == pytest.approx(H - 0.1)  # mirror image


def test_no_crossing_when_the_ball_goes_away_or_is_past():
    assert crossing_y(0.0, 0.0, 1.0, 0.3, -1.255) is None
    assert crossing_y(0.0, 0.0, 0.0, 0.3, -1.255) is None
    assert crossing_y(-1.3, 0.0, -1.0, 0.3, -1.255) is None


def test_prediction_matches_the_mujoco_ball():
    """Launch the real ball (walls only in the way) and compare where it crosses the line."""
    from shared.config import load_config

    cfg = load_config()
    model = world.build_model(cfg.physics, cfg.opponent)
    data = mujoco.MjData(model)
    lay = world.Layout.of(model)
    line = player_line_x(cfg.physics.player_x)
    for vx, vy, bounces in ((-1.5, 0.3, 0), (-1.2, 1.1, 1), (-0.5, 1.0, 2)):
        mujoco.mj_resetData(model, data)
        data.qpos[lay.player_y] = -0.6 if bounces == 1 else 0.6  # out of the ball's way
        data.qvel[0], data.qvel[1] = vx, vy
        mujoco.mj_forward(model, data)
        predicted = crossing_y(0.0, 0.0, vx, vy, line)
        while data.qpos[lay.ball_x] > line:
            mujoco.mj_step(model, data)
        # A compliant contact lasts about 22 ms (the ball's y lags |vy| * 22 ms) and keeps
        # about 98 % of the normal speed (it lags further on the way back): a few
        # centimetres per bounce, where a folding mistake would be tens of centimetres.
        tolerance = 0.005 + 0.05 * abs(vy) * bounces
        assert data.qpos[lay.ball_y] == pytest.approx(predicted, abs=tolerance), (vx, vy)


def test_intercept_target_centres_when_the_ball_goes_away():
    assert intercept_target(state([0.0, 0.3, 1.0, 0.5])) == 0.0
    assert intercept_target(state([0.0, 0.0, 0.0, 0.0])) == 0.0  # resting before a serve
    # A crossing beyond the paddle's travel is clipped to the travel.
    assert intercept_target(state([-1.0, 0.72, -1.0, 0.0])) == pytest.approx(0.6)


# --- the policies' limits and the core ----------------------------------------------------------


def test_tracker_is_proportional_and_clipped():
    assert tracker_velocity(0.05, 0.0, 10.0, 0.8) == pytest.approx(0.5)
    assert tracker_velocity(0.5, 0.0, 10.0, 0.8) == 0.8
    assert tracker_velocity(-0.5, 0.2, 10.0, 0.8) == -0.8
    assert tracker_velocity(math.nan, 0.0, 10.0, 0.8) == 0.0


def test_random_policy_stays_within_limits_and_holds():
    policy = RandomPolicy(0.8, 0.2, seed=5)
    values = [policy(k * 0.01) for k in range(2000)]
    assert max(abs(v) for v in values) <= 0.8
    assert len(set(values)) == 100  # 20 s / 0.2 s: one draw per hold
    assert np.std(values) > 0.3  # spread over the range, not stuck near 0
    again = RandomPolicy(0.8, 0.2, seed=5)
    assert [again(k * 0.01) for k in range(2000)] == values


@pytest.mark.parametrize("agent", ["random", "tracker", "intercept"])
def test_core_answers_each_state_once_stamped_with_its_t(cfg, agent):
    core = BaselineCore(cfg, agent)
    assert core.tick(0.0) == []  # nothing to act on yet
    limit = cfg.physics.paddle_speed
    rng = np.random.default_rng(2)
    for k in range(1, 200):
        t = k * 0.01
        ball = [rng.uniform(-1.2, 1.2), rng.uniform(-0.7, 0.7), *rng.uniform(-3, 3, 2)]
        core.handle("physics/state", state(ball, rng.uniform(-0.6, 0.6), t=t - 0.003))
        out = core.tick(t)
        assert len(out) == 1
        topic, cmd = out[0]
        assert topic == "physics/cmd/paddle" and isinstance(cmd, PaddleCmd)
        assert cmd.t == t - 0.003  # the t of the state it used
        assert abs(cmd.vy) <= limit and cmd.vx == 0.0
        assert core.tick(t + 0.005) == []  # the same state is not answered twice


def test_intercept_core_heads_for_the_crossing(cfg):
    core = BaselineCore(cfg, "intercept")
    core.handle("physics/state", state([0.0, 0.5, -1.0, 0.5], player_y=0.0))
    ((_, cmd),) = core.tick(1.25)
    assert cmd.vy > 0  # the crossing, 0.3225 (one bounce), lies above the paddle


def test_unknown_agent_is_refused(cfg):
    with pytest.raises(ValueError, match="unknown baseline agent"):
        BaselineCore(cfg, "oracle")


def test_node_closes_the_loop_with_the_physics(cfg, router):
    """Physics and tracker nodes over a real router: states carry fresh commands back."""
    with connected_bus(cfg.bus, "probe", connect=[router]) as bus:
        inbox = bus.subscribe("physics/state", Subscription(PhysicsState, latest=False))
        threads = [
            threading.Thread(target=physics_node.main, args=(cfg, [router], 2.0)),
            threading.Thread(target=baseline_node.main, args=(cfg, [router], 2.0)),
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=20)
        time.sleep(0.05)
        received = [m for m, _ in bus.receive(inbox)]
    late = [m for m in received if 1.0 < m.t < 1.9]
    assert late and all(m.cmd_fresh for m in late)
    # Commands answer recent states: never one from the future, never stale (the timeout),
    # and nearly always within a few state periods (a loaded CI machine may stall a thread
    # now and then, so this is a fraction, not a bound on every state).
    lags = [m.t - m.cmd_t for m in late]
    assert all(0.0 <= lag <= cfg.physics.command_timeout_s for lag in lags)
    assert sum(lag <= 0.05 for lag in lags) >= 0.8 * len(lags)
