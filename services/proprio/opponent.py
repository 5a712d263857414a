"""The opponent's paddle as level 3 believes it: its y and its aim, from its policy and sightings.

No level feels the opponent; level 2 sees it when a foveal sample holds its paddle (the
ball locator fits its y beside the ball: ``sensory/belief``'s opponent sighting). Between
sightings level 3 predicts it by the opponent's policy, which the rules state (DESIGN.md:
a scripted player tracking the ball with a speed limit; the ``[opponent]`` config): it
steers at the ball as it was a reaction time r ago, offset by an aim error a drawn anew
for each approach of the ball, vy = clip(K (y_seen + a - oy), -v_max, v_max). The believed
ball stands in for the true one. State s = [oy, a], covariance P:

- over a step tau (at most MAX_STEP_S): oy' = oy + tau E[vy], J = [[1 - k tau, k tau],
  [0, 1]], E[vy] and its slope k = dE[vy]/d(gap) taken over the belief's gap
  y_seen + a - oy (a statistical linearisation of the clip: :meth:`OpponentTrack._policy`);
  P -> J P J' + diag(q tau, 0), q the model's own error (the believed ball is not the
  ball, the actuator not a gain);
- a new approach (the ball seen, r ago, moving toward the opponent, after it was not)
  draws a new aim: a ~ N(0, aim_sd^2), uncorrelated with oy;
- a sighting z of oy taken at t_s <= t (up to a fixation late) is moved to the present by
  the motion the policy predicts since, z + v (t - t_s), its variance grown by q (t - t_s),
  and fused by Kalman with H = [1, 0]. Once the paddle has closed in on its aim point, its
  y against the ball's tells the aim, which sets where it will meet the ball.

oy is kept on its travel |oy| <= travel.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from scipy.special import ndtr

Array = np.ndarray

MAX_STEP_S = 0.01  # the prediction's integration step (s): K tau = 0.1 at the rules' gain
TIME_EPS = 1e-12


class OpponentTrack:
    """Level 3's belief about the opponent's paddle y and aim (see the module doc)."""

    def __init__(
        self,
        travel: float,
        speed: float,
        gain: float,
        reaction_s: float,
        aim_sd: float,
        q: float,
    ) -> None:
        """travel: |oy| bound (m); speed: v_max (m/s); gain: K (1/s); reaction_s: r (s);
        aim_sd: the aim error's sd (m); q: the model's position noise (m^2/s)."""
        if not (travel > 0.0 and speed > 0.0 and gain > 0.0 and q > 0.0):
            raise ValueError(
                f"travel, speed, gain and q must be positive: {travel}, {speed}, {gain}, {q}"
            )
        if not (reaction_s >= 0.0 and aim_sd >= 0.0):
            raise ValueError(f"reaction_s and aim_sd must be >= 0: {reaction_s}, {aim_sd}")
        self.travel, self.speed, self.gain = float(travel), float(speed), float(gain)
        self.reaction_s, self.aim_var, self.q = float(reaction_s), float(aim_sd) ** 2, float(q)
        self.t: float | None = None
        self.sightings = self.approaches = 0
        self._seen: deque[tuple[float, float, float]] = deque()  # (t, ball y, ball vx)
        self._approaching = False
        self.m = np.zeros(2)
        self.P = np.diag([travel**2 / 3.0, self.aim_var])  # anywhere on its travel

    @property
    def y(self) -> float:
        return float(self.m[0])

    @property
    def var(self) -> float:
        """The variance of its y (m^2)."""
        return float(self.P[0, 0])

    def velocity(self) -> float:
        """The policy's expected velocity E[vy] (m/s; see :meth:`_policy`)."""
        return self._policy(self._ball_seen()[0])[0] if self._seen else 0.0

    def velocity_var(self) -> float:
        """Its variance, linearised: slope^2 var(a - oy), at most v_max^2 / 3 (any speed up
        to the limit)."""
        if not self._seen:
            return self.speed**2 / 3.0
        slope = self._policy(self._ball_seen()[0])[1]
        spread = slope**2 * (self.P[0, 0] + self.P[1, 1] - 2.0 * self.P[0, 1])
        return float(min(spread, self.speed**2 / 3.0))

    def predict(self, t: float, ball_y: float, ball_vx: float) -> None:
        """Advance to sim time t (never back), in steps of at most MAX_STEP_S, the believed
        ball at y ball_y moving at ball_vx along x now (what the opponent will see r
        later)."""
        if math.isfinite(ball_y) and math.isfinite(ball_vx):
            self._seen.append((t, float(ball_y), float(ball_vx)))
        while len(self._seen) > 1 and self._seen[1][0] <= t - self.reaction_s:
            self._seen.popleft()  # the newest entry at least r old stays first
        if self.t is None or not self._seen:
            self.t = t
            return
        if t <= self.t:
            return
        seen_y, seen_vx = self._ball_seen()
        approaching = seen_vx > 0.0
        if approaching and not self._approaching:  # a new approach: a new aim
            self.m[1] = 0.0
            self.P[1, :] = self.P[:, 1] = 0.0
            self.P[1, 1] = self.aim_var
            self.approaches += 1
        self._approaching = approaching
        while t - self.t > TIME_EPS:
            tau = min(t - self.t, MAX_STEP_S)
            v, k = self._policy(seen_y)
            J = np.array([[1.0 - k * tau, k * tau], [0.0, 1.0]])
            self.m[0] += v * tau
            self.P = J @ self.P @ J.T
            self.P[0, 0] += self.q * tau
            self.t += tau
            self._bound()
        self.t = t

    def _policy(self, seen_y: float) -> tuple[float, float]:
        """E[vy] and dE[vy]/d(gap) of the policy vy = clip(K g, -v_max, v_max) over the
        belief's gap g = y_seen + a - oy ~ N(mu, s^2) (statistical linearisation: a clip
        linearised at its mean alone has slope 0 when saturated, and a sighting could never
        teach the aim). With c = v_max / K, alpha = (-c - mu) / s, beta = (c - mu) / s:

            E[vy] = K [mu (Phi(beta) - Phi(alpha)) + s (phi(alpha) - phi(beta))]
                    + v_max (1 - Phi(beta)) - v_max Phi(alpha),
            slope = K (Phi(beta) - Phi(alpha)).
        """
        K, v_max = self.gain, self.speed
        mu = seen_y + self.m[1] - self.m[0]
        s = math.sqrt(max(self.P[0, 0] + self.P[1, 1] - 2.0 * self.P[0, 1], 1e-12))
        c = v_max / K
        alpha, beta = (-c - mu) / s, (c - mu) / s
        inside = float(ndtr(beta) - ndtr(alpha))
        pdf = (math.exp(-0.5 * alpha**2) - math.exp(-0.5 * beta**2)) / math.sqrt(2.0 * math.pi)
        v = (
            K * (mu * inside + s * pdf)
            + v_max * (1.0 - float(ndtr(beta)))
            - v_max * float(ndtr(alpha))
        )
        return v, K * inside

    def _ball_seen(self) -> tuple[float, float]:
        """The believed ball (y, vx) as it was r ago (the oldest kept, if none is so old)."""
        _, y, vx = self._seen[0]
        return y, vx

    def update(self, z: float, r: float, t_obs: float) -> None:
        """Fuse a sighting oy(t_obs) = z with variance r (m^2), moved to the present (see
        the module doc); a non-finite one, or r <= 0, is ignored."""
        if not (math.isfinite(z) and math.isfinite(r) and r > 0.0):
            return
        lag = max((self.t if self.t is not None else t_obs) - t_obs, 0.0)
        z_now = z + self.velocity() * lag
        S = self.P[0, 0] + r + self.q * lag
        K = self.P[:, 0] / S
        self.m = self.m + K * (z_now - self.m[0])
        self.P = self.P - np.outer(K, self.P[0, :])
        self.P = 0.5 * (self.P + self.P.T)
        self.sightings += 1
        self._bound()

    def _bound(self) -> None:
        """oy on its travel."""
        self.m[0] = min(max(self.m[0], -self.travel), self.travel)
