"""GameBelief: level 3's generalised filter over the game, with active inference of the paddle.

Wraps :class:`shared.aif.continuous.GeneralizedFilter` with :class:`GameModel`. Each step
takes the sensed paddle y, the ball position evidence (or None) and the target y*:

- generalised precisions Pi_y = kron(R, Pi_z), Pi_z = diag(P_paddle, P_ball, P_ball);
- walls: after each step the generalised ball state is mirrored if the believed ball has
  passed a wall line moving out (:meth:`GameModel.reflect`);
- missing ball evidence (None or any NaN/inf) is a step whose ball sample is the model's
  own prediction g(x + dt x') and whose ball precision is that prediction's, falling
  with the time tau since the last evidence (:meth:`_blind_precision`) down to
  P_ball * ``missing_floor``: the error eps_y is ~0, so nothing pulls the belief, the
  covariance widens with the gap, and the floor keeps -d2F/du2 invertible (the ballistic
  flow alone leaves the ball's position unconstrained: zero precision would make Sigma
  singular);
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
# The ball channels as an index array, built once (a list per step costs a conversion).
_BALL_IDX = np.array(BALL_OBS)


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
        missing_floor: float = 1e-6,
        blind_q: float = 1.0,
        x0: Array | None = None,
        ball_orders: int | None = None,
        action_dt: float | None = None,
    ) -> None:
        """speed_limit: |a| bound (m/s); dt: the step (s); n, d, s: embedding orders and
        smoothness, s = dt / 2 by default (white sampled noise; see shared/aif/README);
        p_paddle, p_ball: sensory precisions (1/m^2; 1e6 is a 1 mm standard deviation);
        pw: Pi_w per state (DEFAULT_PW); pv: precision of y* around its prior; pa: Pi_a;
        missing_floor, blind_q: see :meth:`_blind_precision`; x0: initial order-0 mean;
        ball_orders: orders of motion of the ball evidence that are sensed (None: all n);
        action_dt: the reflex's integration interval per step (None: dt; see
        :class:`GeneralizedFilter`).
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
        self._pz = pz
        # Orders sensed per channel: the paddle's whole motion is felt; the ball evidence is
        # a position snapshot, sensed at its first ``ball_orders`` orders.
        k = n if ball_orders is None else min(max(int(ball_orders), 1), n)
        self._orders = np.array([n, k, k])
        self._last_p_ball = p_ball  # the precision of the newest ball evidence
        self.missing_floor = missing_floor
        self.blind_q = blind_q
        self._blind_s = 0.0  # time since the last ball evidence
        self.t = 0.0
        self.steps = 0
        self.bounces = 0  # believed wall bounces

    def _pz_with_ball(self, p_ball: float) -> Array:
        """Pi_z = diag(P_paddle, p_ball, p_ball)."""
        pz = self._pz.copy()
        pz[_BALL_IDX] = p_ball
        return pz

    def _blind_precision(self) -> float:
        """Precision of the predicted ball sample tau seconds after the last evidence.

        1 / (1 / P + q tau^3 / 3): the position variance a random acceleration of
        intensity q (m^2/s^3) adds in tau to that of the last evidence (precision P),
        floored at P * missing_floor. Continuing from the evidence's own precision matters:
        a blind step far more precise than the noisy sample before it would pin the belief
        to that sample. The belief's
        ball covariance then widens with the gap instead of jumping once (the filter's
        Laplace covariance is instantaneous: it has no memory of how long the ball went
        unseen).
        """
        tau, p = self._blind_s, self._last_p_ball
        var = 1.0 / p + self.blind_q * tau**3 / 3.0
        return max(1.0 / var, p * self.missing_floor)

    def _prediction(self) -> Array:
        """g at the state predicted one step ahead, x + dt x', walls mirrored (the sample
        when blind)."""
        x = self.gf.x
        ahead = x[:2].copy()  # [x + dt x', x']
        ahead[0] += self.dt * x[1]
        self.model.reflect(ahead)
        return self.model.g(ahead[0], self.gf.v[0])

    def step(
        self,
        paddle_y: float,
        ball_xy: Array | None,
        y_star: float,
        t: float | None = None,
        ball_precision: float | None = None,
        action_bounds: tuple[float, float] | None = None,
    ) -> BeliefState:
        """Integrate one sample; return the belief and the clipped action a.

        ball_precision: this evidence's own precision (1/m^2, e.g. moment-matched from
        level 2's q(B)); None uses the constructor's p_ball. action_bounds: (lo, hi) where
        action can have an effect this step, within the speed limit (e.g. hi = 0 with the
        paddle against its upper stop: pushing on would change nothing sensed, and an
        integrating reflex would wind up against the stop).
        """
        predicted = self._prediction()
        ball = None if ball_xy is None else np.asarray(ball_xy, dtype=float)
        seen = ball is not None and ball.shape == (2,) and bool(np.all(np.isfinite(ball)))
        y = predicted.copy()
        if seen:
            y[_BALL_IDX] = ball
        if math.isfinite(paddle_y):  # a NaN body sense is replaced by the prediction too
            y[OBS_PADDLE] = paddle_y
        if not math.isfinite(y_star):
            y_star = float(self.gf.eta[0, 0])  # keep the last target
        self._blind_s = 0.0 if seen else self._blind_s + self.dt
        if seen:
            valid = ball_precision is not None and ball_precision > 0.0
            self._last_p_ball = float(ball_precision) if valid else self._pz[BALL_OBS[0]]
            p_ball = self._last_p_ball
        else:
            p_ball = self._blind_precision()
        self.gf.set_sensory_precision(self._pz_with_ball(p_ball), orders=self._orders)
        self.gf.step(y, eta=np.array([y_star]))
        self.bounces += self.model.reflect(self.gf.x)  # walls: mirrored at the bounce
        # Clipped with Python's min/max (a scalar: np.clip's dispatch costs more than it);
        # as np.clip, an infinite a is clipped and a NaN passes through to be zeroed.
        lo, hi = -self.speed_limit, self.speed_limit
        if action_bounds is not None:
            lo, hi = max(lo, action_bounds[0]), min(hi, action_bounds[1])
        a = min(max(float(self.gf.action()[0]), lo), hi)
        if not math.isfinite(a):
            a = 0.0
        self.gf.a[0] = a
        self.steps += 1
        self.t = self.steps * self.dt if t is None else t
        return BeliefState(
            t=self.t,
            mean=self.gf.x[0].copy(),
            cov=self.gf.cov[:NX, :NX].copy(),
            y_star=y_star,
            free_energy=self.gf.F,
            action=a,
            ball_seen=seen,
        )

    @property
    def paddle_y(self) -> float:
        """Believed paddle y."""
        return float(self.gf.x[0, PY])
