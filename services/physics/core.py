"""Level 0, the world: MuJoCo Pong with Roboschool-like rules and a scripted opponent.

The core owns one MjModel/MjData. ``tick(t)`` steps the simulation to sim time t in whole
MuJoCo steps, checks the game rules once, and returns the true state and any events
(``physics/state``, ``physics/event``) and what the player senses of them: its own paddle,
its touches and the scoreboard (``physics/sense``, ``physics/score``). The
player's paddle follows the newest :class:`PaddleCmd`; a command older than
``physics.command_timeout_s`` (in the core's own sim time) counts as zero velocity, so a
dead agent never stalls the world. The opponent is a scripted controller inside the world.

Randomness comes from two generators seeded from ``physics.seed``: one for serves (three
uniform draws per serve, always, so serve k is the same for every agent) and one for the
opponent's aim noise (which depends on how the rally went).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from shared import geometry as geo
from shared import world
from shared.config import Config, OpponentConfig, PhysicsConfig
from shared.messages import (
    SCORE_KINDS,
    Message,
    PaddleCmd,
    PhysicsEvent,
    PhysicsState,
    PlayerSense,
    ScoreEvent,
)
from shared.service import Output, Subscription

CMD_TOPIC = "physics/cmd/paddle"
STATE_TOPIC = "physics/state"
EVENT_TOPIC = "physics/event"
# What the player senses (its own paddle, its touches, the scoreboard): the agent's way in.
SENSE_TOPIC = "physics/sense"
SCORE_TOPIC = "physics/score"

# A tick never steps more than this much sim time (or 5 state periods, if longer): when
# the wall clock runs ahead (a pause, a slow machine) the lost time is dropped and counted
# rather than replayed in a burst that would make the next tick later still.
MAX_CATCHUP_S = 0.1
# A vy reversal within this distance of a wall's contact line is a wall bounce.
WALL_EVENT_BAND = 0.05
# Serve draws per serve: speed, angle, direction (drawn even when unused).
SERVE_DRAWS = 3
# A change of the ball's velocity over a tick above this (m/s) is a contact: in flight it
# keeps its velocity exactly (no gravity, no drag), so rounding is all that moves it.
TOUCH_DV = 0.05
# How near the player's paddle box (m, beyond the ball's reach of it and what ball and
# paddle travel in the tick) the ball must be for that contact to be the paddle's.
TOUCH_SLACK = 0.01


# --- pure rules ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Serve:
    """A serve's launch velocity and what it was drawn from."""

    speed: float
    angle: float  # rad, from the x axis toward +y
    toward_player: bool

    def velocity(self) -> tuple[float, float]:
        """(vx, vy) = s (d cos a, sin a), d = -1 toward the player (x < 0), +1 otherwise."""
        d = -1.0 if self.toward_player else 1.0
        return d * self.speed * math.cos(self.angle), self.speed * math.sin(self.angle)


def draw_serve(u: np.ndarray, index: int, p: PhysicsConfig) -> Serve:
    """Serve number ``index`` (from 1) from three uniforms u in [0, 1).

    speed = s_min + u0 (s_max - s_min); angle = (2 u1 - 1) a_max; direction from u2 (random),
    from the parity of ``index`` (alternate: odd serves go to the player), or the player.
    """
    speed = p.serve_speed_min + u[0] * (p.serve_speed_max - p.serve_speed_min)
    angle = (2.0 * u[1] - 1.0) * math.radians(p.serve_angle_max_deg)
    if p.serve_toward == "random":
        toward = bool(u[2] < 0.5)
    elif p.serve_toward == "alternate":
        toward = index % 2 == 1
    else:
        toward = True
    return Serve(float(speed), float(angle), toward)


def opponent_velocity(seen_y: float, aim: float, paddle_y: float, o: OpponentConfig) -> float:
    """Opponent command vy = clip(K (y_seen + n - y_paddle), -v_max, v_max).

    y_seen is the ball's y reaction_s ago, n the aim noise of this approach, K the gain.
    """
    vy = o.gain * (seen_y + aim - paddle_y)
    return min(max(vy, -o.speed), o.speed)


def clip_speed(v: float, limit: float) -> float:
    """v clipped to [-limit, limit]; anything not finite counts as 0."""
    if not math.isfinite(v):
        return 0.0
    return min(max(v, -limit), limit)


def touch_gap(ball: np.ndarray, paddle: np.ndarray) -> float:
    """The ball's surface's distance to the paddle's box (m, 0 or less: in contact):

        d = |(max(|bx - px| - t, 0), max(|by - py| - l, 0))| - r,

    t, l the paddle's half thickness and half length, r the ball's radius."""
    dx = max(abs(float(ball[0] - paddle[0])) - world.PADDLE_HALF_THICKNESS, 0.0)
    dy = max(abs(float(ball[1] - paddle[1])) - world.PADDLE_HALF_LENGTH, 0.0)
    return math.hypot(dx, dy) - world.BALL_RADIUS


def sense_of(state: PhysicsState) -> PlayerSense:
    """What the player senses of a world state: its own paddle, its touches, the scoreboard."""
    return PlayerSense(
        t=state.t,
        paddle=state.player.copy(),
        rally_touches=state.rally_touches,
        serve=state.serve,
        in_play=state.in_play,
        score_player=state.score_player,
        score_opponent=state.score_opponent,
    )


def scoreboard_event(event: Message) -> ScoreEvent | None:
    """The scoreboard's copy of a world event (serves, points, timeouts, the player's own
    hits), without the ball's position; None for what the player must see instead (wall
    bounces, the opponent's hits)."""
    if not isinstance(event, PhysicsEvent) or event.kind not in SCORE_KINDS:
        return None
    if event.kind == "hit" and event.side != "player":
        return None
    return ScoreEvent(
        t=event.t,
        kind=event.kind,
        side=event.side,
        serve=event.serve,
        score_player=event.score_player,
        score_opponent=event.score_opponent,
    )


def sign(v: float) -> int:
    return (v > 0.0) - (v < 0.0)


# --- the core ------------------------------------------------------------------------------


class PhysicsCore:
    """The generative process of level 0: world, rules, scripted opponent (a Core)."""

    name = "physics"

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.p: PhysicsConfig = cfg.physics
        self.o: OpponentConfig = cfg.opponent
        self.rate_hz = self.p.state_rate_hz
        self.subscriptions = {CMD_TOPIC: Subscription(PaddleCmd, latest=True)}
        self.model = world.build_model(self.p, self.o)
        self.data = mujoco.MjData(self.model)
        self.layout = world.Layout.of(self.model)
        self.dt = float(self.model.opt.timestep)
        self._init_gather()
        self._init_counters()
        seeds = np.random.SeedSequence(self.p.seed).spawn(2)
        self._serve_rng = np.random.default_rng(seeds[0])
        self._noise_rng = np.random.default_rng(seeds[1])
        self._init_opponent()
        self._max_steps = math.ceil(max(MAX_CATCHUP_S, 5.0 / self.rate_hz) / self.dt - 1e-9)
        self._wall_line = geo.FIELD_HALF_Y - world.BALL_RADIUS - WALL_EVENT_BAND
        mujoco.mj_forward(self.model, self.data)
        self._schedule_serve()

    # --- set-up -----------------------------------------------------------------------

    def _init_gather(self) -> None:
        """Index map from [qpos, qvel, 0] to the (3, 4) state rows ball, player, opponent."""
        m, lay = self.model, self.layout
        nq = m.nq

        def dof(qpos_index: int) -> int:
            joint = int(np.flatnonzero(m.jnt_qposadr == qpos_index)[0])
            return nq + int(m.jnt_dofadr[joint])

        zero = nq + m.nv
        self._gather = np.array(
            [
                *(lay.ball_x, lay.ball_y, dof(lay.ball_x), dof(lay.ball_y)),
                *(lay.player_x, lay.player_y, dof(lay.player_x), dof(lay.player_y)),
                *(zero, lay.opponent_y, zero, dof(lay.opponent_y)),
            ]
        )
        self._offset = np.zeros(12)
        self._offset[4], self._offset[8] = self.p.player_x, self.p.opponent_x
        self._ball_v = (dof(lay.ball_x) - nq, dof(lay.ball_y) - nq)
        # MjData's arrays are views on buffers that live as long as the data: fetch them once
        # (each attribute access builds a new numpy wrapper, a cost paid every tick).
        self._qpos, self._qvel, self._ctrl = self.data.qpos, self.data.qvel, self.data.ctrl
        self._flat = np.zeros(nq + m.nv + 1)  # [qpos, qvel, 0]
        self._nq, self._nqv = nq, nq + m.nv

    def _init_counters(self) -> None:
        self.step_count = 0  # MuJoCo steps done (the benchmark's counter)
        self.time = 0.0  # sim time = step_count * dt
        self._reported_step = -1  # the step count of the last state reported
        self.score = [0, 0]  # player, opponent
        self.hits = 0  # player returns
        self.misses = 0  # balls past the player's goal line
        self.opponent_hits = 0
        self.opponent_misses = 0
        self.timeouts = 0
        self.resumed_at: float | None = None  # the sim time a restarted world resumed from
        self.serve = 1  # number of the current rally, from 1
        self.rallies_done = 0  # rallies ended by a point or a timeout
        self.rally_hits = 0
        self.touches = 0  # contacts the player's paddle felt (returns or not)
        self.rally_touches = 0
        self._touching = False  # the paddle felt the ball at the last tick
        self._ball_v_before: tuple[float, float] | None = None
        self.in_play = False
        self.catchups_capped = 0
        self.dropped_s = 0.0
        self.bad_commands = 0
        self._serve_at = 0.0
        self._rally_start = 0.0
        self._vx_sign = 0
        self._vy_sign = 0
        self._cmd: PaddleCmd | None = None
        self._cmd_vx = self._cmd_vy = 0.0
        self._cmd_arrival = -math.inf
        self._cmd_applied: tuple[float, float] | None = None

    def _init_opponent(self) -> None:
        self._opp_every = max(1, round(1.0 / (self.o.rate_hz * self.dt)))
        delay = round(self.o.reaction_s / (self._opp_every * self.dt))
        self._seen: collections.deque = collections.deque(maxlen=delay + 1)
        self._aim = 0.0
        self._approaching = False

    def resume(self, t0: float) -> None:
        """Start the world at sim time t0 instead of 0 (a restarted world joining peers
        whose clocks read t0): the ball at rest, the next serve serve_delay_s later. The
        step counter starts at round(t0 / dt), so sim time stays step_count * dt."""
        if not (math.isfinite(t0) and t0 >= 0.0):
            raise ValueError(f"cannot resume the world at sim time {t0}")
        self.step_count = round(t0 / self.dt)
        self.time = self.step_count * self.dt
        self.resumed_at = self.time
        self._cmd_arrival = -math.inf
        self._schedule_serve()

    # --- Core protocol ----------------------------------------------------------------

    def handle(self, topic: str, msg: Message) -> None:
        """Take a paddle command; its arrival time (own sim time) decides its freshness."""
        if topic != CMD_TOPIC or not isinstance(msg, PaddleCmd):
            return
        if not all(math.isfinite(float(v)) for v in (msg.t, msg.vx, msg.vy)):
            self.bad_commands += 1  # validated upstream; absurd values never reach MuJoCo
            return
        limit = self.p.paddle_speed
        self._cmd = msg
        self._cmd_vx, self._cmd_vy = clip_speed(msg.vx, limit), clip_speed(msg.vy, limit)
        self._cmd_arrival = self.time

    def tick(self, t: float) -> list[Output]:
        """Step to sim time t (whole steps, capped catch-up), apply the rules, report.

        A tick that takes no step (t within the step already done: the real-time loop
        called again at once after a stall) reports nothing: the world has not moved, and
        a second state at the same sim time would tell its readers time stood still."""
        fresh = self._apply_command()
        t_before, steps_before = self.time, self.step_count
        self._advance(t)
        if self.step_count == steps_before and self._reported_step == steps_before:
            return []
        self._reported_step = self.step_count
        state = self._state_rows()
        events: list[Output] = []
        self._feel(state, t_before)
        self._rules(state[0].tolist(), events)
        if events:  # a rule may have moved the ball (point, timeout, serve)
            state = self._state_rows()
        truth = self._state_message(state, fresh)
        scores = [(SCORE_TOPIC, s) for _, e in events if (s := scoreboard_event(e)) is not None]
        return [(STATE_TOPIC, truth), (SENSE_TOPIC, sense_of(truth)), *events, *scores]

    def extra_stats(self) -> dict[str, Any]:
        attempts = self.hits + self.misses
        return {
            "score": list(self.score),
            "hits": self.hits,
            "misses": self.misses,
            "hit_rate": self.hits / attempts if attempts else None,
            "touches": self.touches,
            "serve": self.serve,
            "rallies": self.rallies_done,
            "timeouts": self.timeouts,
            "opponent_hits": self.opponent_hits,
            "opponent_misses": self.opponent_misses,
            "steps": self.step_count,
            "sim_time": self.time,
            "catchups_capped": self.catchups_capped,
            "dropped_s": self.dropped_s,
            "bad_commands": self.bad_commands,
            "resumed_at": self.resumed_at,
        }

    # --- stepping ---------------------------------------------------------------------

    def _apply_command(self) -> bool:
        """Write the player's actuator controls; a stale or missing command is zero."""
        fresh = self._cmd is not None and self.time - self._cmd_arrival <= (
            self.p.command_timeout_s + 1e-9
        )
        ctrl = (self._cmd_vx, self._cmd_vy) if fresh else (0.0, 0.0)
        if ctrl != self._cmd_applied:  # MjData writes cost; commands change less often
            self._ctrl[self.layout.act_player_vx] = ctrl[0]
            self._ctrl[self.layout.act_player_vy] = ctrl[1]
            self._cmd_applied = ctrl
        return fresh

    def _advance(self, t: float) -> None:
        """Step n = floor((t - dropped) / dt) - steps_done times, at most the catch-up cap.

        The opponent's controller runs every ``_opp_every`` steps, so the steps are cut
        into chunks at its update instants.
        """
        target = math.floor((t - self.dropped_s) / self.dt + 1e-6)
        n = target - self.step_count
        if n > self._max_steps:
            self.catchups_capped += 1
            self.dropped_s += (n - self._max_steps) * self.dt
            n = self._max_steps
        while n > 0:
            to_update = self._opp_every - self.step_count % self._opp_every
            chunk = min(n, to_update)
            mujoco.mj_step(self.model, self.data, nstep=chunk)
            self.step_count += chunk
            n -= chunk
            if chunk == to_update:
                self._opponent_update()
        self.time = self.step_count * self.dt

    def _opponent_update(self) -> None:
        """Record the ball, look at it as it was reaction_s ago, steer toward it."""
        qpos, qvel = self._qpos, self._qvel
        lay = self.layout
        self._seen.append((qpos[lay.ball_y], qvel[self._ball_v[0]]))
        seen_y, seen_vx = self._seen[0]
        approaching = seen_vx > 0.0
        if approaching and not self._approaching:  # a new approach: a new aim error
            self._aim = float(self._noise_rng.normal(0.0, self.o.noise_m))
        self._approaching = approaching
        vy = opponent_velocity(float(seen_y), self._aim, float(qpos[lay.opponent_y]), self.o)
        self._ctrl[lay.act_opponent_vy] = vy

    def _state_rows(self) -> np.ndarray:
        """(3, 4) rows [x, y, vx, vy] of ball, player, opponent in world coordinates."""
        flat = self._flat
        flat[: self._nq] = self._qpos
        flat[self._nq : self._nqv] = self._qvel
        return (flat[self._gather] + self._offset).reshape(3, 4)

    def _state_message(self, rows: np.ndarray, fresh: bool) -> PhysicsState:
        return PhysicsState(
            t=self.time,
            ball=rows[0],
            player=rows[1],
            opponent=rows[2],
            score_player=self.score[0],
            score_opponent=self.score[1],
            serve=self.serve,
            rally_hits=self.rally_hits,
            rally_touches=self.rally_touches,
            in_play=self.in_play,
            cmd_t=float(self._cmd.t) if self._cmd is not None else -1.0,
            cmd_fresh=fresh,
        )

    # --- touch ----------------------------------------------------------------------------

    def _feel(self, rows: np.ndarray, t_before: float) -> None:
        """Count the onsets of the player's paddle's contacts with the ball (its touch
        sense, which level 3 reads): the ball's velocity changed over the tick by
        |dv| > TOUCH_DV, the impulse m dv the paddle took back (Newton's third law), while
        the ball was within reach of its box (:func:`touch_gap`). A contact lasts about a
        millisecond (the ball's 2.7 g on a 20 kN/m contact), under one MuJoCo step, so it
        is known by what it did, not looked for in MjData's contact list at the tick. A hit
        is a touch; so is a meeting with the paddle's end edge that does not turn the ball
        (no hit: the ball crawls along the face). A wall's contact (vy alone, the ball at
        the wall) nearer than the paddle's is the wall's."""
        ball, player = rows[0], rows[1]
        v = (float(ball[2]), float(ball[3]))
        before, self._ball_v_before = self._ball_v_before, v
        touching = False
        if self.in_play and before is not None:
            dvx, dvy = v[0] - before[0], v[1] - before[1]
            if math.hypot(dvx, dvy) > TOUCH_DV:
                travel = (math.hypot(*v) + self.p.paddle_speed) * (self.time - t_before)
                gap = touch_gap(ball[:2], player[:2])
                wall_gap = world.BALL_HALF_Y - abs(float(ball[1]))
                by_wall = abs(dvx) <= TOUCH_DV and wall_gap < gap
                touching = gap <= travel + TOUCH_SLACK and not by_wall
        if touching and not self._touching:
            self.touches += 1
            self.rally_touches += 1
        self._touching = touching

    # --- rules --------------------------------------------------------------------------

    def _rules(self, ball: list[float], out: list[Output]) -> None:
        """Serve, hits, walls, points and the rally timeout, checked once per tick."""
        if not self.in_play:
            if self.time >= self._serve_at - 1e-9:
                self._launch(out)
            return
        x, y, vx, vy = ball
        sx, sy = sign(vx), sign(vy)
        if sx and self._vx_sign and sx != self._vx_sign:
            self._hit("player" if x < 0 else "opponent", ball, out)
        if sy and self._vy_sign and sy != self._vy_sign and abs(y) >= self._wall_line:
            out.append(self._event("wall", "none", ball))
        self._vx_sign = sx or self._vx_sign
        self._vy_sign = sy or self._vy_sign
        if x < -self.p.goal_x:
            self._point("opponent", ball, out)
        elif x > self.p.goal_x:
            self._point("player", ball, out)
        elif self.time - self._rally_start > self.p.rally_timeout_s:
            self.timeouts += 1
            out.append(self._event("timeout", "none", ball))
            self._end_rally()

    def _hit(self, side: str, ball: list[float], out: list[Output]) -> None:
        if side == "player":
            self.hits += 1
            self.rally_hits += 1
        else:
            self.opponent_hits += 1
        out.append(self._event("hit", side, ball))

    def _point(self, winner: str, ball: list[float], out: list[Output]) -> None:
        if winner == "player":
            self.score[0] += 1
            self.opponent_misses += 1
        else:
            self.score[1] += 1
            self.misses += 1
        out.append(self._event("point", winner, ball))
        self._end_rally()

    def _end_rally(self) -> None:
        """Ball back to rest at the centre; the next rally serves after the delay."""
        self.rallies_done += 1
        self.serve += 1
        self.rally_hits = self.rally_touches = 0
        self.in_play = False
        self._place_ball(0.0, 0.0)
        self._schedule_serve()

    def _schedule_serve(self) -> None:
        self._serve_at = self.time + self.p.serve_delay_s

    def _launch(self, out: list[Output]) -> None:
        """Serve from the centre with the next draw of the serve generator."""
        serve = draw_serve(self._serve_rng.random(SERVE_DRAWS), self.serve, self.p)
        vx, vy = serve.velocity()
        self._place_ball(vx, vy)
        self.in_play = True
        self._rally_start = self.time
        self._vx_sign, self._vy_sign = sign(vx), sign(vy)
        out.append(self._event("serve", "player" if serve.toward_player else "opponent", None))

    def _place_ball(self, vx: float, vy: float) -> None:
        d, lay = self.data, self.layout
        d.qpos[lay.ball_x] = d.qpos[lay.ball_y] = 0.0
        d.qvel[self._ball_v[0]], d.qvel[self._ball_v[1]] = vx, vy
        self._ball_v_before = None  # a velocity the rules set is no contact's
        mujoco.mj_forward(self.model, d)

    def _event(self, kind: str, side: str, ball: list[float] | None) -> Output:
        if ball is None:
            ball_arr = self._state_rows()[0].copy()
        else:
            ball_arr = np.array(ball, dtype=np.float64)
        return (
            EVENT_TOPIC,
            PhysicsEvent(
                t=self.time,
                kind=kind,
                side=side,
                serve=self.serve,
                score_player=self.score[0],
                score_opponent=self.score[1],
                ball=ball_arr,
            ),
        )
