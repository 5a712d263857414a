"""The Pong world's MuJoCo model: MJCF text, named joints and actuators, segmentation classes.

Both the physics service (which steps it) and the camera (which renders its own copy) build
the model from here, so they can never disagree about the world.

Degrees of freedom (qpos order): ball_x, ball_y (slide joints: the ball is planar and does
not spin), player_x, player_y, opponent_y. Actuators are velocity servos on the paddle
joints with ctrlrange = the speed limit, so a paddle never moves faster than its limit.
"""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede `import mujoco`

from dataclasses import dataclass

import mujoco
import numpy as np

from shared import geometry as geo
from shared.config import OpponentConfig, PhysicsConfig

BALL_RADIUS = 0.025
PADDLE_HALF_LENGTH = 0.15  # along y
PADDLE_HALF_THICKNESS = 0.02  # along x
WALL_HALF_THICKNESS = 0.05
Z = 0.05  # height of the ball's and paddles' centres above the table
# The ball centre's reachable band: |y| <= BALL_HALF_Y (the side walls' contact line).
BALL_HALF_Y = geo.FIELD_HALF_Y - BALL_RADIUS
# The paddle centre's travel: |y| <= PADDLE_HALF_Y (its joint range).
PADDLE_HALF_Y = geo.FIELD_HALF_Y - PADDLE_HALF_LENGTH

# Segmentation classes (the vision models' z): index = class id.
CLASSES = ("background", "ball", "player", "opponent")

# Contact: direct stiffness and damping (solref < 0) keep collisions near-elastic at a 2 ms
# step; positive time constants dissipate almost all of the ball's energy. Zero damping gains
# about 0.3 % per bounce from the discrete integration; a damping of 2 1/s brings the normal
# restitution to about 0.98 (wall and paddle, still or moving; tests/test_physics.py measures
# it). Steps much above 2 ms make this stiffness erratic (about +-5 % at 4 ms).
CONTACT_STIFFNESS = 20000.0  # k (1/s^2): solref's direct stiffness
CONTACT_DAMPING = 2.0  # b (1/s): solref's direct damping
CONTACT = (
    f'solref="{-CONTACT_STIFFNESS:g} {-CONTACT_DAMPING:g}" solimp="0.99 0.99 0.001" '
    'condim="1" margin="0"'
)


def contact_restitution(k: float = CONTACT_STIFFNESS, b: float = CONTACT_DAMPING) -> float:
    """The normal restitution of a contact whose penetration r obeys MuJoCo's direct
    reference dynamics r'' = -b r' - k r (a damped spring, mass-free): it leaves after half
    a damped period with its speed scaled by e = exp(-pi zeta / sqrt(1 - zeta^2)), zeta = b /
    (2 sqrt(k)). 0.978 for the contact here (tests/test_physics.py measures it on the wall
    at normal incidence); frictionless (condim 1), so the tangential velocity is kept."""
    zeta = b / (2.0 * math.sqrt(k))
    return math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta * zeta))


RESTITUTION = contact_restitution()


def fold(y: float | np.ndarray, half: float = BALL_HALF_Y) -> float | np.ndarray:
    """Position after specular reflections between walls at -h and +h (scalar or array).

    The unfolded line y is mapped back by u = (y + h) mod 4h; y' = u - h if u <= 2h,
    else 3h - u (a triangle wave of period 4h).
    """
    u = np.mod(y + half, 4.0 * half)
    out = np.where(u <= 2.0 * half, u - half, 3.0 * half - u)
    return float(out) if out.ndim == 0 else out


def mirrored(y: float | np.ndarray, half: float = BALL_HALF_Y) -> bool | np.ndarray:
    """Whether reaching the unfolded y took an odd number of reflections (the y axis is
    then mirrored): (y + h) mod 4h > 2h, the falling half of :func:`fold`'s wave."""
    return np.mod(y + half, 4.0 * half) > 2.0 * half


@dataclass(frozen=True)
class Grey:
    """Grey levels of the rendered objects (the retina sees luminance only)."""

    table: float = 0.15
    ball: float = 1.0
    player: float = 0.6
    opponent: float = 0.45


def play_area(physics: PhysicsConfig) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): the corners (min x, min y), (max x, max y) of where the ball's centre can
    be while a rally goes on: |x| <= goal_x (beyond, a point ends it; between a paddle's
    face and its goal line lies a ball that passed the paddle, or one crawling past its
    end), |y| <= BALL_HALF_Y (the side walls' contact line)."""
    half = np.array([physics.goal_x, BALL_HALF_Y])
    return -half, half


def mjcf(physics: PhysicsConfig, opponent: OpponentConfig, grey: Grey = Grey()) -> str:
    """The world's MJCF text for the given physics and opponent parameters."""
    y_limit = PADDLE_HALF_Y
    half_x = physics.player_x_range / 2
    wall_y = geo.FIELD_HALF_Y + WALL_HALF_THICKNESS
    wall_len = geo.FIELD_HALF_X * 2

    def rgba(g: float) -> str:
        return f"{g} {g} {g} 1"

    return f"""<mujoco model="aifpong">
  <option timestep="{physics.timestep}" gravity="0 0 0" integrator="implicitfast"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{geo.IMAGE_WIDTH}" offheight="{geo.IMAGE_HEIGHT}"/>
    <headlight ambient="1 1 1" diffuse="0 0 0" specular="0 0 0"/>
  </visual>
  <default>
    <geom {CONTACT}/>
  </default>
  <worldbody>
    <geom name="table" type="plane" size="{geo.FIELD_HALF_X * 1.2} {geo.FIELD_HALF_Y * 1.2} 0.1"
          rgba="{rgba(grey.table)}" contype="0" conaffinity="0"/>
    <geom name="wall_top" type="box" pos="0 {wall_y} {Z}"
          size="{wall_len} {WALL_HALF_THICKNESS} {Z}" rgba="{rgba(grey.table)}"
          contype="1" conaffinity="2"/>
    <geom name="wall_bottom" type="box" pos="0 {-wall_y} {Z}"
          size="{wall_len} {WALL_HALF_THICKNESS} {Z}" rgba="{rgba(grey.table)}"
          contype="1" conaffinity="2"/>
    <body name="ball" pos="0 0 {Z}">
      <joint name="ball_x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="ball_y" type="slide" axis="0 1 0" damping="0"/>
      <geom name="ball" type="sphere" size="{BALL_RADIUS}" mass="0.0027"
            rgba="{rgba(grey.ball)}" contype="2" conaffinity="1"/>
    </body>
    <body name="player" pos="{physics.player_x} 0 {Z}">
      <joint name="player_x" type="slide" axis="1 0 0" limited="true"
             range="{-half_x - 1e-6} {half_x + 1e-6}"/>
      <joint name="player_y" type="slide" axis="0 1 0" limited="true"
             range="{-y_limit} {y_limit}"/>
      <geom name="player" type="box" mass="0.2"
            size="{PADDLE_HALF_THICKNESS} {PADDLE_HALF_LENGTH} {Z}"
            rgba="{rgba(grey.player)}" contype="1" conaffinity="2"/>
    </body>
    <body name="opponent" pos="{physics.opponent_x} 0 {Z}">
      <joint name="opponent_y" type="slide" axis="0 1 0" limited="true"
             range="{-y_limit} {y_limit}"/>
      <geom name="opponent" type="box" mass="0.2"
            size="{PADDLE_HALF_THICKNESS} {PADDLE_HALF_LENGTH} {Z}"
            rgba="{rgba(grey.opponent)}" contype="1" conaffinity="2"/>
    </body>
    <camera name="top" pos="0 0 2" mode="fixed" projection="orthographic"
            fovy="{2 * geo.FIELD_HALF_Y}"/>
  </worldbody>
  <actuator>
    <velocity name="player_vx" joint="player_x" kv="{physics.paddle_kv}"
              ctrlrange="{-physics.paddle_speed} {physics.paddle_speed}" ctrllimited="true"/>
    <velocity name="player_vy" joint="player_y" kv="{physics.paddle_kv}"
              ctrlrange="{-physics.paddle_speed} {physics.paddle_speed}" ctrllimited="true"/>
    <velocity name="opponent_vy" joint="opponent_y" kv="{physics.paddle_kv}"
              ctrlrange="{-opponent.speed} {opponent.speed}" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


def build_model(physics: PhysicsConfig, opponent: OpponentConfig) -> mujoco.MjModel:
    """Compile the world model."""
    return mujoco.MjModel.from_xml_string(mjcf(physics, opponent))


@dataclass(frozen=True)
class Layout:
    """Addresses of the named joints (qpos/qvel) and actuators of a compiled model."""

    ball_x: int
    ball_y: int
    player_x: int
    player_y: int
    opponent_y: int
    act_player_vx: int
    act_player_vy: int
    act_opponent_vy: int
    geom_class: np.ndarray  # geom id -> class index in CLASSES (0 for table and walls)

    @classmethod
    def of(cls, model: mujoco.MjModel) -> Layout:
        def qadr(name: str) -> int:
            return int(model.jnt_qposadr[model.joint(name).id])

        geom_class = np.zeros(model.ngeom, dtype=np.int64)
        for index, name in enumerate(CLASSES[1:], start=1):
            geom_class[model.geom(name).id] = index
        return cls(
            ball_x=qadr("ball_x"),
            ball_y=qadr("ball_y"),
            player_x=qadr("player_x"),
            player_y=qadr("player_y"),
            opponent_y=qadr("opponent_y"),
            act_player_vx=model.actuator("player_vx").id,
            act_player_vy=model.actuator("player_vy").id,
            act_opponent_vy=model.actuator("opponent_vy").id,
            geom_class=geom_class,
        )


def set_pose(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    layout: Layout,
    player_rest_x: float,
    ball: np.ndarray,
    player: np.ndarray,
    opponent: np.ndarray,
) -> None:
    """Put ball and paddles at world (x, y) from state arrays [x, y, vx, vy]; mj_forward.

    Joint positions are offsets from the bodies' rest positions: the ball's is the origin,
    the player's (player_rest_x, 0), the opponent's (opponent_x, 0) (it slides in y only).
    """
    qpos = data.qpos
    qpos[layout.ball_x], qpos[layout.ball_y] = ball[0], ball[1]
    qpos[layout.player_x] = player[0] - player_rest_x
    qpos[layout.player_y] = player[1]
    qpos[layout.opponent_y] = opponent[1]
    mujoco.mj_forward(model, data)
