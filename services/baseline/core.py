"""Baseline agents for the player paddle: random, tracker and intercept.

They read ``physics/state`` (the true world state: these are the yardsticks the active
inference agent is compared against) and send ``physics/cmd/paddle`` stamped with the t of
the state they used. Policies are pure functions; the core only holds the newest state and
the random agent's generator.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from shared import world
from shared.config import Config
from shared.messages import Message, PaddleCmd, PhysicsState
from shared.service import Output, Subscription

STATE_TOPIC = "physics/state"
CMD_TOPIC = "physics/cmd/paddle"
AGENTS = ("random", "tracker", "intercept")


# --- pure prediction ----------------------------------------------------------------------


def crossing_y(
    x: float, y: float, vx: float, vy: float, line_x: float, half: float = world.BALL_HALF_Y
) -> float | None:
    """Where the ball's centre crosses x = line_x moving toward -x, walls folded.

    tau = (line_x - x) / vx, y* = fold(y + vy tau, h); None when the ball does not move
    toward the line (vx >= 0) or is already past it. Bounces are taken as instantaneous
    and elastic; MuJoCo's compliant contact lasts about 22 ms and keeps about 98 % of the
    normal speed, which shifts the real crossing by a few centimetres per bounce.
    """
    if vx >= 0.0 or x < line_x:
        return None
    tau = (line_x - x) / vx
    return world.fold(y + vy * tau, half)


def player_line_x(player_x: float) -> float:
    """The ball centre's x at contact with the player paddle's face: x_p + d_p + r."""
    return player_x + world.PADDLE_HALF_THICKNESS + world.BALL_RADIUS


# --- pure policies --------------------------------------------------------------------------


def clip(v: float, limit: float) -> float:
    """v clipped to [-limit, limit] (not finite -> 0)."""
    if not math.isfinite(v):
        return 0.0
    return min(max(v, -limit), limit)


def tracker_velocity(ball_y: float, paddle_y: float, gain: float, limit: float) -> float:
    """vy = clip(K (y_ball - y_paddle), -v_max, v_max)."""
    return clip(gain * (ball_y - paddle_y), limit)


def intercept_target(state: PhysicsState) -> float:
    """The y the paddle should be at: the predicted crossing, else the centre.

    While the ball moves away (or rests before a serve) the paddle returns to y = 0, the
    place from which every crossing is nearest on average.
    """
    x, y, vx, vy = (float(v) for v in state.ball)
    target = crossing_y(x, y, vx, vy, player_line_x(float(state.player[0])))
    if target is None:
        return 0.0
    return min(max(target, -world.PADDLE_HALF_Y), world.PADDLE_HALF_Y)


def intercept_velocity(state: PhysicsState, gain: float, limit: float) -> float:
    """vy = clip(K (y* - y_paddle), -v_max, v_max), y* from intercept_target."""
    return clip(gain * (intercept_target(state) - float(state.player[1])), limit)


class RandomPolicy:
    """vy ~ U(-v_max, v_max), redrawn every hold seconds of sim time (seeded)."""

    def __init__(self, limit: float, hold_s: float, seed: int) -> None:
        self.limit, self.hold_s = limit, hold_s
        self.rng = np.random.default_rng(seed)
        self.vy = 0.0
        self.next_draw = -math.inf

    def __call__(self, t: float) -> float:
        if t >= self.next_draw - 1e-9:  # ticks at k * period land on the deadline exactly
            self.vy = float(self.rng.uniform(-self.limit, self.limit))
            self.next_draw = t + self.hold_s
        return self.vy


# --- the core --------------------------------------------------------------------------------


class BaselineCore:
    """A scripted player: reads the newest physics state, sends a paddle velocity (a Core)."""

    name = "baseline"

    def __init__(self, cfg: Config, agent: str | None = None) -> None:
        agent = cfg.baseline.agent if agent is None else agent
        if agent not in AGENTS:
            raise ValueError(f"unknown baseline agent {agent!r}; known: {', '.join(AGENTS)}")
        self.agent = agent
        self.b = cfg.baseline
        self.limit = cfg.physics.paddle_speed
        self.rate_hz = self.b.rate_hz
        # wake: over the bus the agent answers each state as it arrives, as in the lockstep
        # run, where it ticks right after the physics at the same instant.
        self.subscriptions = {STATE_TOPIC: Subscription(PhysicsState, latest=True, wake=True)}
        self.state: PhysicsState | None = None
        self.answered_t = -math.inf  # t of the newest state a command was sent for
        self.random = RandomPolicy(self.limit, self.b.random_hold_s, self.b.seed)
        self.commands = 0

    def handle(self, topic: str, msg: Message) -> None:
        if topic == STATE_TOPIC and isinstance(msg, PhysicsState):
            self.state = msg

    def tick(self, t: float) -> list[Output]:
        """One command per new state, stamped with that state's t (nothing new: nothing).

        Re-sending a command for a state already answered would add no information, and
        its old t would make the loop latency look longer than it is.
        """
        state = self.state
        if state is None or state.t <= self.answered_t:
            return []
        self.answered_t = state.t
        vy = self.velocity(state, t)
        self.commands += 1
        return [(CMD_TOPIC, PaddleCmd(t=state.t, vy=vy))]

    def velocity(self, state: PhysicsState, t: float) -> float:
        """The chosen agent's paddle velocity for this state (m/s, within the limit)."""
        if self.agent == "random":
            return clip(self.random(t), self.limit)
        if self.agent == "tracker":
            return tracker_velocity(
                float(state.ball[1]), float(state.player[1]), self.b.tracker_gain, self.limit
            )
        return intercept_velocity(state, self.b.intercept_gain, self.limit)

    def extra_stats(self) -> dict[str, Any]:
        return {"agent": self.agent, "commands": self.commands}
