"""The camera's pure core: eye plant, rendering of the latest world state, foveal samples.

Inputs (latest-value delivery): ``physics/state`` (the pose to render) and
``camera/cmd/eye`` (eye velocity and acuity). Outputs: ``camera/fovea`` every tick,
``camera/frame`` at frame_rate_hz. Time is only what tick(t) and the messages say; the one
impure part is the renderer (an EGL context owned by the thread that builds the core).

Eye plant, in normalised units (shared.geometry: e = (nx, ny) in [-1, 1]^2):

    de/dt = a(t),   a = u * min(1, s / |u|)   while  t - t_u <= tau,   a = 0 afterwards,

with u the commanded velocity stamped t_u, s = eye_speed and tau = command_timeout_s. The
speed limit caps the *norm* of u, keeping its direction (a saccade goes where it was aimed,
only slower); e is clipped to the square [-1, 1]^2 after each step.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from shared import world
from shared.config import Config
from shared.messages import EyeCmd, Fovea, Frame, Message, PhysicsState, Pyramid
from shared.service import Output, Subscription
from shared.vision import wavelets
from shared.vision.render import FrameRenderer, grey_to_uint8

STATE_TOPIC = "physics/state"
EYE_CMD_TOPIC = "camera/cmd/eye"
FOVEA_TOPIC = "camera/fovea"
FRAME_TOPIC = "camera/frame"
# Sim time running back by more than this means the world restarted: start the schedules
# and the eye clock over instead of waiting for the old time to come back.
RESTART_S = 1.0


# --- the eye plant (pure functions) -----------------------------------------------------


def limit_speed(u: np.ndarray, speed: float) -> np.ndarray:
    """a = u * min(1, s / |u|): the command's direction kept, its norm capped at s."""
    norm = math.hypot(float(u[0]), float(u[1]))
    return u * (speed / norm) if norm > speed else u.copy()


def time_in_force(t_prev: float, t: float, cmd_t: float, timeout: float) -> float:
    """Length of [t_prev, t] during which a command stamped cmd_t holds: the command lapses
    at cmd_t + timeout, so dt = max(0, min(t, cmd_t + timeout) - t_prev)."""
    return max(0.0, min(t, cmd_t + timeout) - t_prev)


def step_eye(e: np.ndarray, a: np.ndarray, dt: float) -> np.ndarray:
    """e' = clip(e + a dt, -1, 1) (explicit Euler is exact: a is constant over the step)."""
    return np.clip(e + a * dt, -1.0, 1.0)


def wall_velocity(e: np.ndarray, a: np.ndarray) -> np.ndarray:
    """de/dt at e: a, with each component pushing past the border |e_i| = 1 set to zero."""
    blocked = ((e >= 1.0) & (a > 0)) | ((e <= -1.0) & (a < 0))
    return np.where(blocked, 0.0, a)


@dataclass(frozen=True)
class EyeState:
    """Eye position e, velocity de/dt in force, acuity h, and the sim time it holds at."""

    e: np.ndarray
    velocity: np.ndarray
    acuity: int
    t: float


def advance_eye(
    eye: EyeState, cmd: EyeCmd | None, t: float, speed: float, timeout: float
) -> EyeState:
    """The eye at sim time t >= eye.t under the latest command (None: no command yet).

    The command moves the eye only while it is in force (time_in_force); its acuity holds
    until the next command, stale or not (acuity is a state of the eye, not a velocity).
    """
    if cmd is None:
        zero = np.zeros(2)
        return EyeState(eye.e, zero, eye.acuity, max(t, eye.t))
    a = limit_speed(np.array([cmd.vx, cmd.vy], dtype=np.float64), speed)
    e = step_eye(eye.e, a, time_in_force(eye.t, t, cmd.t, timeout))
    fresh = t - cmd.t <= timeout
    velocity = wall_velocity(e, a) if fresh else np.zeros(2)
    return EyeState(e, velocity, int(cmd.acuity), max(t, eye.t))


# --- schedules in sim time --------------------------------------------------------------


@dataclass
class Schedule:
    """Events due every 1 / rate_hz of sim time, without drift and without bursts."""

    period: float
    next_t: float = -math.inf

    def due(self, t: float) -> bool:
        """True when t has reached the next deadline; the deadline then moves one period on
        (or to t + period when more than a period late, so a stall is never caught up)."""
        if t < self.next_t - 1e-9:
            return False
        late = t - self.next_t > self.period
        self.next_t = t + self.period if late else self.next_t + self.period
        return True

    def reset(self) -> None:
        self.next_t = -math.inf


@dataclass(frozen=True)
class Snapshot:
    """One rendered frame: grey image, its pyramid, the state's t; its 8-bit copy made
    when first asked for (camera/frame publishes a few frames a second of the renders)."""

    grey: np.ndarray
    pyramid: wavelets.HaarPyramid
    frame_t: float

    @functools.cached_property
    def image(self) -> np.ndarray:
        """round(255 I), uint8 (the Frame message's image)."""
        return grey_to_uint8(self.grey)


# --- the core ---------------------------------------------------------------------------


class CameraCore:
    """Level 0 camera: renders physics states, keeps the pyramid, moves and samples the eye."""

    name = "camera"

    def __init__(self, cfg: Config, renderer: FrameRenderer | None = None) -> None:
        cam = cfg.camera
        self.cfg = cam
        self.rate_hz = cam.eye_rate_hz
        self.subscriptions = {
            STATE_TOPIC: Subscription(PhysicsState, latest=True),
            EYE_CMD_TOPIC: Subscription(EyeCmd, latest=True),
        }
        self.player_rest_x = cfg.physics.player_x
        self.model = world.build_model(cfg.physics, cfg.opponent)
        self.data = mujoco.MjData(self.model)
        self.layout = world.Layout.of(self.model)
        self.renderer = renderer or FrameRenderer(self.model)
        self.state: PhysicsState | None = None
        self.cmd: EyeCmd | None = None
        self.new_state = False
        self.eye = EyeState(np.zeros(2), np.zeros(2), cam.initial_acuity, -math.inf)
        self.render_schedule = Schedule(1.0 / cam.render_rate_hz)
        self.frame_schedule = Schedule(1.0 / cam.frame_rate_hz)
        # Replaced whole, never mutated: queryables read it from zenoh threads.
        self.snapshot: Snapshot | None = None
        self.samples = 0
        self.frames = 0

    # -- inputs --

    def handle(self, topic: str, msg: Message) -> None:
        """Keep the newest state (flagging it for the next render) and eye command."""
        if topic == STATE_TOPIC and isinstance(msg, PhysicsState):
            self.state, self.new_state = msg, True
        elif topic == EYE_CMD_TOPIC and isinstance(msg, EyeCmd):
            self.cmd = msg

    # -- the tick --

    def tick(self, t: float) -> list[Output]:
        """Move the eye to t; render if due and a new state came; sample; maybe a frame."""
        self._follow_clock(t)
        self.eye = advance_eye(
            self.eye, self.cmd, t, self.cfg.eye_speed, self.cfg.command_timeout_s
        )
        if self.new_state and self.render_schedule.due(t):
            self.snapshot = self._render(self.state)
            self.new_state = False
        snap = self.snapshot
        if snap is None:
            return []  # nothing seen yet: no output before the first state
        stamp = self._input_t()
        out: list[Output] = [(FOVEA_TOPIC, self._fovea(snap, stamp))]
        if self.frame_schedule.due(t):
            self.frames += 1
            out.append((FRAME_TOPIC, self._frame(snap, stamp)))
        return out

    def _follow_clock(self, t: float) -> None:
        """The eye clock starts at the first tick; a large step back in sim time is a
        restarted world: start the clocks over."""
        if not math.isfinite(self.eye.t):
            self.eye = EyeState(self.eye.e, self.eye.velocity, self.eye.acuity, t)
        elif t < self.eye.t - RESTART_S:
            self.eye = EyeState(self.eye.e, np.zeros(2), self.eye.acuity, t)
            self.render_schedule.reset()
            self.frame_schedule.reset()

    def _input_t(self) -> float:
        """t of the newest input used: the rendered state's or the eye command's."""
        ts = [self.snapshot.frame_t] if self.snapshot is not None else []
        if self.cmd is not None:
            ts.append(self.cmd.t)
        return max(ts)

    def _render(self, state: PhysicsState) -> Snapshot:
        world.set_pose(
            self.model,
            self.data,
            self.layout,
            self.player_rest_x,
            state.ball,
            state.player,
            state.opponent,
        )
        grey = self.renderer.grey(self.data)
        return Snapshot(grey, wavelets.pyramid(grey), float(state.t))

    def _fovea(self, snap: Snapshot, stamp: float) -> Fovea:
        e = self.eye.e
        cells, coeffs = wavelets.foveal_sample(snap.pyramid, e[0], e[1], self.eye.acuity)
        self.samples += 1
        return Fovea(
            t=stamp,
            eye=e.copy(),
            eye_velocity=self.eye.velocity.copy(),
            acuity=self.eye.acuity,
            cells=cells,
            coeffs=coeffs,
            frame_t=snap.frame_t,
        )

    def _frame(self, snap: Snapshot, stamp: float) -> Frame:
        return Frame(t=stamp, image=snap.image, eye=self.eye.e.copy(), acuity=self.eye.acuity)

    # -- queries and health --

    def pyramid_message(self) -> Pyramid:
        """The latest frame's pyramid (t = that frame's state t), from cached arrays only:
        this runs in zenoh threads, which must never touch the EGL context."""
        snap = self.snapshot
        if snap is None:
            raise LookupError("camera has not rendered a frame yet")
        return wavelets.to_message(snap.pyramid, t=snap.frame_t)

    def extra_stats(self) -> dict[str, Any]:
        return {
            "render_ms": round(self.renderer.render_ms, 4),
            "renders": self.renderer.renders,
            "samples": self.samples,
            "frames": self.frames,
            "eye": [round(float(v), 4) for v in self.eye.e],
            "acuity": self.eye.acuity,
        }

    def close(self) -> None:
        """Release the renderer's GL contexts (from the thread that created the core)."""
        self.renderer.close()
