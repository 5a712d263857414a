"""The world: contacts (restitution), game rules, commands, determinism, the node's clock."""

from __future__ import annotations

import dataclasses
import itertools
import math
import threading
import time

import mujoco
import numpy as np
import pytest

from services.physics import node as physics_node
from services.physics.core import PhysicsCore, draw_serve, opponent_velocity
from shared import geometry as geo
from shared import world
from shared.bus import connected_bus
from shared.config import Config
from shared.messages import PaddleCmd, PhysicsEvent, PhysicsState, PlayerSense, ScoreEvent, layout
from shared.service import Subscription

# --- helpers ---------------------------------------------------------------------------------


def with_keys(cfg: Config, **sections: dict) -> Config:
    """cfg with some keys of some sections replaced: with_keys(cfg, physics={...})."""
    changes = {
        name: dataclasses.replace(getattr(cfg, name), **keys) for name, keys in sections.items()
    }
    return dataclasses.replace(cfg, **changes)


def run(core: PhysicsCore, until_s: float, cmd_vy: float | None = None) -> list:
    """Tick at the state rate up to until_s (optionally commanding vy each tick); outputs."""
    out = []
    period = 1.0 / core.rate_hz
    k = round(core.time / period)
    while core.time < until_s - 1e-9:
        k += 1
        if cmd_vy is not None:
            core.handle("physics/cmd/paddle", PaddleCmd(t=core.time, vy=cmd_vy))
        out.extend(core.tick(k * period))
    return out


def events(outputs: list, kind: str | None = None) -> list[PhysicsEvent]:
    return [
        m for topic, m in outputs if topic == "physics/event" and (kind is None or m.kind == kind)
    ]


def states(outputs: list) -> list[PhysicsState]:
    return [m for topic, m in outputs if topic == "physics/state"]


# --- restitution: the contact solver alone, on the world model ---------------------------------


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    from shared.config import load_config

    cfg = load_config()
    return world.build_model(cfg.physics, cfg.opponent)


def bounce(model: mujoco.MjModel, data: mujoco.MjData, normal_axis: int) -> float:
    """Step until the ball has reversed along normal_axis and left contact: |v_out| / |v_in|."""
    v_in = math.hypot(data.qvel[0], data.qvel[1])
    start_sign = np.sign(data.qvel[normal_axis])
    for _ in range(20000):
        mujoco.mj_step(model, data)
        if np.sign(data.qvel[normal_axis]) == -start_sign and data.ncon == 0:
            return math.hypot(data.qvel[0], data.qvel[1]) / v_in
    raise AssertionError("the ball never came back")


SPEEDS = (0.3, 1.0, 2.0, 3.5)
ANGLES_DEG = (0.0, 30.0, 60.0)


def test_restitution_on_a_wall(model):
    data = mujoco.MjData(model)
    layout = world.Layout.of(model)
    ratios = []
    for speed in SPEEDS:
        for angle in np.radians(ANGLES_DEG):
            mujoco.mj_resetData(model, data)
            data.qpos[layout.ball_y] = 0.5
            data.qvel[0], data.qvel[1] = speed * math.sin(angle), speed * math.cos(angle)
            ratios.append(bounce(model, data, normal_axis=1))
    assert min(ratios) >= 0.95 and max(ratios) <= 1.0, ratios


def test_the_restitution_derived_from_the_contact_is_the_measured_one(model):
    """world.RESTITUTION, derived from the contact's solref as a damped spring, is what a ball
    meeting a wall at normal incidence keeps of its speed (within 0.005 at 0.3-3.5 m/s)."""
    data = mujoco.MjData(model)
    layout = world.Layout.of(model)
    for speed in SPEEDS:
        mujoco.mj_resetData(model, data)
        data.qpos[layout.ball_y] = 0.5
        data.qvel[1] = speed
        assert bounce(model, data, normal_axis=1) == pytest.approx(world.RESTITUTION, abs=0.005)


@pytest.mark.parametrize("paddle_vy", [0.0, 0.8, -0.8])
def test_restitution_on_the_player_paddle(model, paddle_vy):
    """Still and sliding paddle (servoed by its actuator), ball hitting its face."""
    data = mujoco.MjData(model)
    lay = world.Layout.of(model)
    face = -1.3 + world.PADDLE_HALF_THICKNESS + world.BALL_RADIUS
    ratios = []
    for speed in SPEEDS:
        for angle in np.radians(ANGLES_DEG):
            mujoco.mj_resetData(model, data)
            vx, vy = -speed * math.cos(angle), speed * math.sin(angle)
            data.qpos[lay.ball_x] = face + 0.1  # a short flight keeps the paddle in its range
            data.qvel[0], data.qvel[1] = vx, vy
            data.ctrl[lay.act_player_vy] = paddle_vy
            data.qvel[3] = paddle_vy  # dof order: ball x, ball y, player x, player y, opponent y
            # Put the paddle where its centre meets the ball on arrival: a face hit.
            arrival = (face - data.qpos[lay.ball_x]) / vx
            data.qpos[lay.player_y] = (vy - paddle_vy) * arrival
            ratios.append(bounce(model, data, normal_axis=0))
            assert abs(data.qpos[lay.ball_y] - data.qpos[lay.player_y]) < 0.3  # it was the face
    assert min(ratios) >= 0.95 and max(ratios) <= 1.0, ratios


# --- rules ------------------------------------------------------------------------------------


def test_serve_draws_stay_within_config(cfg):
    rng = np.random.default_rng(3)
    p = cfg.physics
    for k in range(1, 500):
        serve = draw_serve(rng.random(3), k, p)
        vx, vy = serve.velocity()
        assert p.serve_speed_min <= math.hypot(vx, vy) <= p.serve_speed_max + 1e-12
        assert abs(math.degrees(math.atan2(vy, -vx))) <= p.serve_angle_max_deg + 1e-9
        assert vx < 0  # serve_toward = "player"
    alternate = dataclasses.replace(p, serve_toward="alternate")
    directions = [draw_serve(rng.random(3), k, alternate).toward_player for k in (1, 2, 3, 4)]
    assert directions == [True, False, True, False]


def test_a_resumed_world_starts_at_its_peers_time_and_serves_after_the_delay(cfg):
    """resume(t0): sim time goes on from t0 (whole steps), the ball at rest, a serve
    serve_delay_s later; a resume to a time that is no time is refused."""
    core = PhysicsCore(cfg)
    core.resume(123.456)
    assert core.time == pytest.approx(123.456, abs=core.dt)
    out = run(core, core.time + cfg.physics.serve_delay_s + 0.05)
    first = states(out)[0]
    assert 123.456 < first.t <= 123.456 + 2.0 / core.rate_hz and not first.in_play
    serve = events(out, "serve")
    assert len(serve) == 1
    assert serve[0].t == pytest.approx(core.resumed_at + cfg.physics.serve_delay_s, abs=0.011)
    assert core.extra_stats()["resumed_at"] == core.resumed_at
    for bad in (math.nan, -1.0, math.inf):
        with pytest.raises(ValueError, match="resume"):
            PhysicsCore(cfg).resume(bad)


def test_serve_from_the_centre_after_the_delay(cfg):
    core = PhysicsCore(cfg)
    out = run(core, cfg.physics.serve_delay_s + 0.05)
    serve = events(out, "serve")
    assert len(serve) == 1 and serve[0].side == "player"
    assert serve[0].t == pytest.approx(cfg.physics.serve_delay_s, abs=1.0 / core.rate_hz)
    ball = serve[0].ball
    assert abs(ball[0]) < 1e-9 and abs(ball[1]) < 1e-9  # from the centre
    speed = math.hypot(ball[2], ball[3])
    assert cfg.physics.serve_speed_min <= speed <= cfg.physics.serve_speed_max
    before = [s for s in states(out) if s.t < serve[0].t]
    assert before and all(not s.in_play and s.ball[2] == 0.0 for s in before)


def test_hit_event_when_the_paddle_returns_the_ball(cfg):
    """A straight serve onto the still paddle comes back: a player hit, counted."""
    core = PhysicsCore(with_keys(cfg, physics={"serve_angle_max_deg": 0.0}))
    out = run(core, 2.0)
    hits = events(out, "hit")
    assert hits and hits[0].side == "player"
    assert hits[0].ball[0] < -1.1 and hits[0].ball[2] > 0  # at the player's paddle, going out
    assert core.hits >= 1 and core.misses == 0
    assert core.extra_stats()["hit_rate"] == 1.0


@pytest.mark.parametrize(
    ("offset", "touched", "hit"), [(0.0, True, True), (0.165, True, False), (0.185, False, False)]
)
def test_the_paddle_feels_each_contact_the_scoreboard_counts_returns(cfg, offset, touched, hit):
    """A straight serve along y = 0 onto the still paddle, its centre at y = -offset: met by
    its face (offset 0) the ball is returned, a touch and a hit; met by its end edge (the
    ball's centre 0.165 m from the paddle's, beyond the face's 0.15) it is not turned back,
    a touch without a hit, and it goes on past the goal line; passing 1 cm clear of the
    end (0.185 m) it is neither."""
    core = PhysicsCore(
        with_keys(cfg, physics={"serve_angle_max_deg": 0.0, "serve_toward": "player"})
    )
    core.data.qpos[core.layout.player_y] = -offset
    mujoco.mj_forward(core.model, core.data)
    out = run(core, cfg.physics.serve_delay_s + 1.2)
    rally = [s for s in states(out) if s.serve == 1]
    assert rally[-1].rally_touches == int(touched) and rally[-1].rally_hits == int(hit)
    assert core.extra_stats()["touches"] == int(touched)
    assert bool(events(out, "point")) is not hit


def test_point_and_score_when_the_player_misses(cfg):
    """Paddle driven to the far wall, a straight serve passes the goal line: opponent's point."""
    core = PhysicsCore(with_keys(cfg, physics={"serve_angle_max_deg": 0.0}))
    out = run(core, 1.6, cmd_vy=cfg.physics.paddle_speed)  # the second serve comes at 1.64 s
    points = events(out, "point")
    assert points and points[0].side == "opponent"
    assert points[0].ball[0] < -cfg.physics.goal_x
    assert (points[0].score_player, points[0].score_opponent) == (0, 1)
    assert core.score == [0, 1] and core.misses == 1 and core.hits == 0
    assert core.extra_stats()["hit_rate"] == 0.0
    after = [s for s in states(out) if s.t > points[0].t]
    assert after[0].serve == 2 and not after[0].in_play
    assert abs(after[0].ball[0]) < 1e-9  # back at the centre, waiting for the next serve


def test_rally_timeout_reserves_without_a_point(cfg):
    """A straight ball between two perfect paddles never ends: a timeout and a new serve."""
    core = PhysicsCore(
        with_keys(
            cfg,
            physics={"serve_angle_max_deg": 0.0, "rally_timeout_s": 2.0},
            opponent={"noise_m": 0.0},
        )
    )
    out = run(core, 3.0)
    timeouts = events(out, "timeout")
    assert len(timeouts) == 1 and timeouts[0].side == "none"
    assert timeouts[0].t == pytest.approx(cfg.physics.serve_delay_s + 2.0, abs=0.02)
    assert core.score == [0, 0] and core.timeouts == 1 and core.rallies_done == 1
    serves = events(out, "serve")
    assert [e.serve for e in serves] == [1, 2]
    assert serves[1].t == pytest.approx(timeouts[0].t + cfg.physics.serve_delay_s, abs=0.02)


def test_wall_event(cfg):
    core = PhysicsCore(with_keys(cfg, physics={"serve_speed_min": 2.0}))
    out = run(core, 8.0)
    walls = events(out, "wall")
    assert walls
    assert all(abs(e.ball[1]) > geo.FIELD_HALF_Y - world.BALL_RADIUS - 0.06 for e in walls)


def test_the_player_senses_its_paddle_touches_and_scoreboard_and_nothing_else(cfg):
    """Each world state comes with the player's sense of it at the same t (its paddle, its
    touches, the scoreboard; no ball, no opponent), and the scoreboard's events are the
    world's serves, points, timeouts and the player's own hits, without the ball."""
    core = PhysicsCore(with_keys(cfg, physics={"serve_speed_min": 2.0}))
    out = run(core, 8.0, cmd_vy=0.3)
    truth, senses = states(out), [m for topic, m in out if topic == "physics/sense"]
    assert len(senses) == len(truth) > 700
    for state, sense in zip(truth, senses, strict=True):
        assert sense.t == state.t and np.array_equal(sense.paddle, state.player)
        assert (sense.serve, sense.in_play, sense.rally_touches) == (
            state.serve,
            state.in_play,
            state.rally_touches,
        )
        assert (sense.score_player, sense.score_opponent) == (
            state.score_player,
            state.score_opponent,
        )
    assert not {"ball", "opponent"} & set(layout(PlayerSense).names)
    world_events = events(out)
    assert {e.kind for e in world_events} >= {"serve", "wall", "point"}
    scored = [m for topic, m in out if topic == "physics/score"]
    told = [
        e
        for e in world_events
        if e.kind in ("serve", "point", "timeout") or (e.kind, e.side) == ("hit", "player")
    ]
    assert [(e.t, e.kind, e.side, e.serve) for e in scored] == [
        (e.t, e.kind, e.side, e.serve) for e in told
    ]
    assert "ball" not in layout(ScoreEvent).names


# --- commands ----------------------------------------------------------------------------------


def test_command_moves_the_paddle_then_times_out(cfg):
    core = PhysicsCore(cfg)
    core.handle("physics/cmd/paddle", PaddleCmd(t=0.0, vy=0.5))
    out = run(core, 0.15)
    moving = states(out)[-1]
    assert moving.cmd_fresh and moving.cmd_t == 0.0
    assert moving.player[3] == pytest.approx(0.5, abs=0.02)
    out = run(core, 0.6)  # no new command: stale after command_timeout_s = 0.2 s
    stale = [s for s in states(out) if s.t > cfg.physics.command_timeout_s + 0.05]
    assert stale and all(not s.cmd_fresh for s in stale)
    assert abs(stale[-1].player[3]) < 1e-3  # treated as zero: the paddle stopped
    assert stale[-1].player[1] == pytest.approx(stale[-2].player[1], abs=1e-4)


def test_no_command_means_cmd_t_minus_one(cfg):
    state = states(PhysicsCore(cfg).tick(0.05))[0]
    assert state.cmd_t == -1.0 and not state.cmd_fresh and state.t == pytest.approx(0.05)


def test_the_paddle_speed_limit_holds(cfg):
    core = PhysicsCore(cfg)
    out = run(core, 0.6, cmd_vy=-100.0)  # the largest the schema allows
    speeds = [abs(s.player[3]) for s in states(out)]
    assert max(speeds) <= cfg.physics.paddle_speed * 1.001
    assert max(speeds) > cfg.physics.paddle_speed * 0.95  # it does go at the limit
    assert min(s.player[1] for s in states(out)) >= -(geo.FIELD_HALF_Y - 0.15) - 0.01


def test_the_opponent_policy_is_bounded(cfg):
    o = cfg.opponent
    assert opponent_velocity(10.0, 0.0, 0.0, o) == o.speed
    assert opponent_velocity(-10.0, 0.0, 0.0, o) == -o.speed
    assert opponent_velocity(0.1, 0.02, 0.1, o) == pytest.approx(o.gain * 0.02)


# --- determinism and catch-up -------------------------------------------------------------------


def trajectory(cfg: Config, cmd: float) -> tuple[np.ndarray, list]:
    core = PhysicsCore(cfg)
    out = run(core, 12.0, cmd_vy=cmd)
    rows = np.array([np.concatenate([s.ball, s.player, s.opponent]) for s in states(out)])
    serves = [tuple(e.ball[2:]) for e in events(out, "serve")]
    return rows, serves


def test_same_seed_same_world_and_same_serves_for_any_agent(cfg):
    a, serves_a = trajectory(cfg, 0.3)
    b, serves_b = trajectory(cfg, 0.3)
    assert np.array_equal(a, b) and serves_a == serves_b
    c, serves_c = trajectory(cfg, -0.6)  # another agent: other rallies, the same serves
    assert not np.array_equal(a, c)
    n = min(len(serves_a), len(serves_c))
    assert n >= 2 and serves_a[:n] == serves_c[:n]
    _, serves_d = trajectory(with_keys(cfg, physics={"seed": 7}), 0.3)
    assert serves_d[0] != serves_a[0]


def test_catch_up_is_capped_and_counted(cfg):
    core = PhysicsCore(cfg)
    state = states(core.tick(100.0))[0]  # the wall clock jumped 100 s ahead
    assert state.t <= 0.1 + 1e-9 and core.catchups_capped == 1
    assert core.dropped_s == pytest.approx(100.0 - state.t)
    state = states(core.tick(100.01))[0]  # then it goes on at the normal pace
    assert state.t == pytest.approx(0.11) and core.catchups_capped == 1


def test_a_tick_that_takes_no_step_reports_nothing(cfg):
    """The real-time loop called again within the step already done (at once after a
    stall) finds the world unmoved: no second state at the same sim time."""
    core = PhysicsCore(cfg)
    first = states(core.tick(0.0))
    assert [s.t for s in first] == [0.0]  # the world as it starts is reported once
    assert core.tick(0.0) == [] and core.tick(core.dt * 0.5) == []
    assert [s.t for s in states(core.tick(0.01))] == [pytest.approx(0.01)]
    assert core.tick(0.01 + core.dt * 0.4) == []


def test_stats_report_the_game(cfg):
    core = PhysicsCore(cfg)
    run(core, 5.0)
    stats = core.extra_stats()
    assert stats["score"] == [core.score[0], core.score[1]]
    assert stats["serve"] == core.serve >= 2  # a still paddle misses some of the first serves
    assert stats["hits"] + stats["misses"] >= 1 and core.step_count == 2500


# --- the node over a real router ----------------------------------------------------------------


def test_node_keeps_real_time(cfg, router):
    with connected_bus(cfg.bus, "probe", connect=[router]) as bus:
        inbox = bus.subscribe("physics/state", Subscription(PhysicsState, latest=False))
        started = time.time()
        thread = threading.Thread(target=physics_node.main, args=(cfg, [router], 1.5))
        thread.start()
        thread.join(timeout=20)
        elapsed = time.time() - started
        received = bus.receive(inbox)
    assert not thread.is_alive()
    assert len(received) > 100
    last = received[-1][0]
    assert last.t == pytest.approx(1.5, abs=0.15)  # sim time followed the wall clock
    assert last.t <= elapsed
    ts = [m.t for m, _ in received]
    assert all(b > a for a, b in itertools.pairwise(ts))
