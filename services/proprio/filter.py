"""GameBelief: level 3's generalised filter over the game, with active inference of the paddle.

Wraps :class:`shared.aif.continuous.GeneralizedFilter` with :class:`GameModel`. Each step
takes the sensed paddle y, the ball's generalised sample and the target y*:

- the paddle channel is embedded from its samples (a dense 100 Hz sense) with
  Pi = kron(R, P_paddle) over its n orders;
- the ball channels are given as generalised data y~ = (position, velocity, 0, ...) from
  the ball's evidence embedding (:class:`.ball.BallEmbedding`), sensed at orders 0 and 1
  with the sensing floor's precision P_ball: sparse, irregular evidence has no motion to
  read off its samples, so its motion comes estimated, and the belief follows the
  estimate; the ball's reported covariance is the estimate's own (a filtering
  covariance), not the filter's curvature, which would echo only the floor;
- walls: after each step the generalised ball state is mirrored if the believed ball has
  passed a wall line moving out (:meth:`GameModel.reflect`);
- action (ADEM): the sensed paddle velocity is what action changes, dy~/da = 1 at order 1
  of the paddle channel, so da/dt = -dy~/da' Pi_y eps_y - Pi_a a: the paddle is driven to
  move as the belief, attracted to y*, predicts it moves. a is clipped to the speed limit
  after each step (and kept clipped inside the filter, so it never winds up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.aif.continuous import GeneralizedFilter

from .model import BALL_OBS, NV, NX, NY, OBS_PADDLE, PY, GameModel

Array = np.ndarray

# Pw per state: the kinematic identities (position' = velocity) are near exact; the ball's
# velocities change at hits, which the flow does not foresee (walls are mirrored, not
# flowed); the paddles' motion follows their attractors loosely.
DEFAULT_PW = np.array([1e4, 1e4, 1.0, 1.0, 1e4, 1e2, 1e2, 1.0])


@dataclass(frozen=True)
class BeliefState:
    """One step's output: order-0 means and covariance of x, y*, F and the action a."""

    t: float
    mean: Array  # (NX,) [bx, by, bvx, bvy, py, pvy, oy, ovy]
    cov: Array  # (NX, NX) order-0 block of Sigma
    y_star: float
    free_energy: float
    action: float  # paddle velocity command, m/s, within the speed limit
    ball_seen: bool


class GameBelief:
    """Level 3's belief about ball and paddles and its paddle command (see module doc)."""

    def __init__(
        self,
        speed_limit: float,
        dt: float = 0.01,
        model: GameModel | None = None,
        n: int = 3,
        d: int = 2,
        s: float | None = None,
        p_paddle: float = 1e6,
        p_ball: float = 1e6,
        pw: Array | None = None,
        pv: float = 1e4,
        pa: float = 1e-2,
        x0: Array | None = None,
        action_dt: float | None = None,
    ) -> None:
        """speed_limit: |a| bound (m/s); dt: the step (s); n, d, s: embedding orders and
        smoothness, s = dt / 2 by default (white sampled noise; see shared/aif/README);
        p_paddle: the paddle's sensory precision (1/m^2; 1e6 is a 1 mm standard
        deviation); p_ball: the ball's before any evidence embedding is given;
        pw: Pi_w per state (DEFAULT_PW); pv: precision of y* around its prior; pa: Pi_a;
        x0: initial order-0 mean; action_dt: the reflex's integration interval per step
        (None: dt; see :class:`GeneralizedFilter`).
        """
        self.model = model or GameModel()
        self.speed_limit = float(speed_limit)
        self.dt = dt
        effect = np.zeros((n * NY, 1))
        effect[NY + OBS_PADDLE, 0] = 1.0  # order 1 (velocity) of the paddle channel
        pz = np.array([p_paddle, p_ball, p_ball])
        m = self.model
        self.gf = GeneralizedFilter(
            m.f,
            m.g,
            NX,
            NV,
            NY,
            Pz=pz,
            Pw=DEFAULT_PW if pw is None else pw,
            Pv=pv,
            n=n,
            d=d,
            s=dt / 2 if s is None else s,
            dt=dt,
            x0=x0,
            df_dx=m.df_dx,
            df_dv=m.df_dv,
            dg_dx=m.dg_dx,
            dg_dv=m.dg_dv,
            dy_da=effect,
            Pa=pa,
            action_dt=action_dt,
        )
        self.n = n
        # Pi_y's paddle block, kron(R, P_paddle) on the paddle channel's n orders, built once.
        # The ball is sensed at orders 0 and 1 (position and velocity: the embedding's).
        self.gf.set_sensory_precision(pz, orders=np.array([n, min(n, 2), min(n, 2)]))
        self.t = 0.0
        self.steps = 0
        self.bounces = 0  # believed wall bounces

    def step(
        self,
        paddle_y: float,
        ball_m: Array,
        ball_P: Array,
        y_star: float,
        t: float | None = None,
        action_bounds: tuple[float, float] | None = None,
        ball_seen: bool = False,
    ) -> BeliefState:
        """Integrate one step; return the belief and the clipped action a.

        ball_m (4,) [bx, by, bvx, bvy] and ball_P (4, 4): the ball's evidence embedding at
        this step (its generalised sample and covariance); ball_seen: whether a sighting
        went into it this step (reported only). action_bounds: (lo, hi) where action can
        have an effect this step, within the speed limit (e.g. hi = 0 with the paddle
        against its upper stop: pushing on would change nothing sensed, and an integrating
        reflex would wind up against the stop).
        """
        x = self.gf.x
        felt = math.isfinite(paddle_y)
        if not felt:  # a NaN body sense is replaced by its prediction
            paddle_y = float(x[0, PY] + self.dt * x[1, PY])
        if not math.isfinite(y_star):
            y_star = float(self.gf.eta[0, 0])  # keep the last target
        m = np.asarray(ball_m, dtype=float)
        y = np.array([paddle_y, m[0], m[1]])
        y_tilde = np.full((self.n, NY), np.nan)
        y_tilde[:, BALL_OBS[0] :] = 0.0
        y_tilde[0, BALL_OBS[0] :] = m[:2]
        if self.n > 1:
            y_tilde[1, BALL_OBS[0] :] = m[2:]
        self.gf.step(y, eta=np.array([y_star]), y_tilde=y_tilde)
        self.bounces += self.model.reflect(self.gf.x)  # walls: mirrored at the bounce
        # Clipped with Python's min/max (a scalar: np.clip's dispatch costs more than it);
        # as np.clip, an infinite a is clipped and a NaN passes through to be zeroed.
        lo, hi = -self.speed_limit, self.speed_limit
        if action_bounds is not None:
            lo, hi = max(lo, action_bounds[0]), min(hi, action_bounds[1])
        a = min(max(float(self.gf.action()[0]), lo), hi)
        if not math.isfinite(a) or not felt:
            # Unfelt, the reflex has no error to act on and would hold its last command:
            # a body that cannot be felt is not driven.
            a = 0.0
        self.gf.a[0] = a
        self.steps += 1
        self.t = self.steps * self.dt if t is None else t
        cov = self.gf.cov[:NX, :NX].copy()
        # The ball's uncertainty is the embedding's (a filtering covariance); the filter's
        # curvature would only echo the sensing floor it was given. So is its mean: the
        # filter's own ball velocity lags the embedding's at bounces and between sightings,
        # and a mean without its own covariance would mislead whoever reads the two together.
        cov[:4, :] = cov[:, :4] = 0.0
        cov[:4, :4] = ball_P
        mean = self.gf.x[0].copy()
        mean[:4] = m
        return BeliefState(
            t=self.t,
            mean=mean,
            cov=cov,
            y_star=y_star,
            free_energy=self.gf.F,
            action=a,
            ball_seen=ball_seen,
        )

    @property
    def paddle_y(self) -> float:
        """Believed paddle y."""
        return float(self.gf.x[0, PY])
