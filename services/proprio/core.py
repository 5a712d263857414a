"""Level 3 as a core: believe the game from physics states, move the paddle, predict the ball.

Each tick that finds a new ``physics/state``:

1. the filter (:class:`GameBelief`) advances by whole steps of dt = 1 / rate_hz of sim time
   up to the state's t (a state lost on the bus becomes a step without evidence, so the
   belief's clock never drifts from the world's);
2. its sensations are the paddle's y (proprioception) and the ball evidence, here the
   oracle (:class:`OracleEvidence`: the true position degraded by rate, noise and dropout
   to emulate vision), each with its precision;
3. the target y* is the believed ball y, clipped to the paddle's travel (tracking; level 4's
   target arrives with it);
4. it publishes the action a = -dF/da as ``physics/cmd/paddle`` and the belief with ball
   predictions for level 2 (:func:`predict_ball`) as ``proprio/belief``, both stamped with
   the t of the state used.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from shared import world
from shared.config import Config
from shared.messages import Message, PaddleCmd, PhysicsState, ProprioBelief, SensoryBelief
from shared.service import Output, Subscription

from .filter import BeliefState, GameBelief
from .model import BVX, BVY, BX, BY, OVY, OY, PVY, PY, GameModel

POSITIONS = (BX, BY, PY, OY)
VELOCITIES = (BVX, BVY, PVY, OVY)

STATE_TOPIC = "physics/state"
CMD_TOPIC = "physics/cmd/paddle"
BELIEF_TOPIC = "proprio/belief"
SENSORY_TOPIC = "sensory/belief"
# Level 2's what posterior must give the ball at least this to count as having seen it.
SEEN_BALL_P = 0.5
# A gap of more steps than this (a restart, a paused world) is not replayed step by step:
# the belief jumps its clock to the state and takes it as one step.
MAX_CATCHUP_STEPS = 10
# Beyond these the belief has diverged (the table is 3 m long; serves are 2 m/s at most).
SANE_RANGE_M = 20.0
SANE_SPEED_M_S = 50.0
# The paddle counts as against its stop this close to the end of its travel (MuJoCo's joint
# limit is soft: the paddle presses a few mm past it).
STOP_MARGIN_M = 0.002
# A state this fraction of a filter step early still gets its step (see _steps_to).
EARLY_FRACTION = 0.25
# Due times are k / rate; a state stamped a hair before one still counts as on time.
TIME_EPS = 1e-9

Array = np.ndarray


class OracleEvidence:
    """The true ball position as evidence, degraded to emulate vision (seeded, pure).

    A sample is due every 1 / rate_hz of sim time (rate 0: at every call); a due sample is
    lost with probability ``dropout``, else returned with N(0, noise^2) added per axis. Its
    precision is 1 / (noise^2 + floor^2): the noise the oracle adds plus the sensing floor
    the model always assumes.
    """

    def __init__(self, rate_hz: float, noise_m: float, dropout: float, floor_m: float, seed: int):
        self.rate_hz, self.noise_m, self.dropout = rate_hz, noise_m, dropout
        self.precision = 1.0 / (noise_m**2 + floor_m**2)
        self.rng = np.random.default_rng(seed)
        self.next_due = -math.inf
        self.samples = self.dropped = 0

    def __call__(self, t: float, ball_xy: Array) -> Array | None:
        """Evidence of the ball position at sim time t, or None (not due, or lost)."""
        if t + TIME_EPS < self.next_due:
            return None
        if self.rate_hz > 0:
            self.next_due = (math.floor(t * self.rate_hz + TIME_EPS) + 1) / self.rate_hz
        # Both draws every time, so the noise sequence does not depend on the dropout.
        lost = self.rng.random() < self.dropout
        noise = self.rng.normal(0.0, self.noise_m, 2) if self.noise_m > 0 else np.zeros(2)
        if lost:
            self.dropped += 1
            return None
        self.samples += 1
        return np.asarray(ball_xy, dtype=float) + noise


def predict_ball(
    mean: Array, cov: Array, horizons: Array, q: float, half: float = world.BALL_HALF_Y
) -> tuple[Array, Array]:
    """Ball position moments tau seconds ahead under the ballistic flow, walls folded.

    mean, cov: (4,), (4, 4) over [bx, by, bvx, bvy]. With F_tau = [I, tau I] (2 x 4):
    m_tau = F_tau mean, y folded between the walls (:func:`shared.world.fold`);
    C_tau = F_tau cov F_tau' + q tau^3 / 3 I (a random acceleration of intensity q);
    after an odd number of reflections the y axis is mirrored, so cov(x, y) changes sign.
    Returns (k, 2) means and (k, 2, 2) covariances for the k horizons.
    """
    tau = np.asarray(horizons, dtype=float)
    c, drift = cov, q * tau**3 / 3.0
    # The entries of F_tau cov F_tau' written out (one small array op each, not k matmuls).
    means = np.empty((len(tau), 2))
    means[:, 0] = mean[0] + tau * mean[2]
    means[:, 1] = mean[1] + tau * mean[3]
    covs = np.empty((len(tau), 2, 2))
    covs[:, 0, 0] = c[0, 0] + tau * (c[0, 2] + c[2, 0]) + tau**2 * c[2, 2] + drift
    covs[:, 1, 1] = c[1, 1] + tau * (c[1, 3] + c[3, 1]) + tau**2 * c[3, 3] + drift
    covs[:, 0, 1] = c[0, 1] + tau * (c[0, 3] + c[2, 1]) + tau**2 * c[2, 3]
    covs[:, 1, 0] = covs[:, 0, 1]
    flip = world.mirrored(means[:, 1], half)
    means[:, 1] = world.fold(means[:, 1], half)
    covs[flip, 0, 1] *= -1.0
    covs[flip, 1, 0] *= -1.0
    return means, covs


def stop_bounds(paddle_y: float) -> tuple[float, float]:
    """Where a paddle velocity can act: not outward against a stop (|y| at the travel's
    end, within STOP_MARGIN_M); everywhere otherwise (also when the paddle is not sensed)."""
    lo, hi = -math.inf, math.inf
    if paddle_y >= world.PADDLE_HALF_Y - STOP_MARGIN_M:
        hi = 0.0
    elif paddle_y <= -world.PADDLE_HALF_Y + STOP_MARGIN_M:
        lo = 0.0
    return lo, hi


def _sane(result: BeliefState) -> bool:
    """A belief worth acting on: finite, positions within SANE_RANGE_M of the centre and
    speeds under SANE_SPEED_M_S (a diverging filter passes through huge finite values
    before it overflows)."""
    mean = result.mean
    return bool(
        np.isfinite(mean).all()
        and np.isfinite(result.cov).all()
        and math.isfinite(result.free_energy)
        and np.abs(mean[list(POSITIONS)]).max() < SANE_RANGE_M
        and np.abs(mean[list(VELOCITIES)]).max() < SANE_SPEED_M_S
    )


def belief_from_config(cfg: Config) -> GameBelief:
    """Level 3's filter with the precisions, orders and gains of ``cfg.proprio``."""
    p = cfg.proprio
    return GameBelief(
        speed_limit=cfg.physics.paddle_speed,
        dt=1.0 / p.rate_hz,
        model=GameModel(lam=p.paddle_relaxation, kappa=p.target_gain),
        n=p.embedding_order,
        d=p.cause_order,
        s=p.smoothness_s,
        p_paddle=1.0 / p.paddle_sd_m**2,
        p_ball=1.0 / p.ball_sd_m**2,
        pw=np.asarray(p.state_precision, dtype=float),
        pv=p.target_precision,
        pa=p.action_precision,
        missing_floor=p.missing_floor,
        blind_q=p.blind_q,
        ball_orders=p.ball_evidence_orders,
        action_dt=p.action_time_s,
    )


class ProprioCore:
    """Level 3: the game believed in continuous time, the paddle moved by active inference."""

    name = "proprio"

    def __init__(self, cfg: Config) -> None:
        p = cfg.proprio
        self.cfg, self._full_cfg = p, cfg
        self.rate_hz = p.rate_hz
        self.dt = 1.0 / p.rate_hz
        # wake: answer each state as it arrives (as the lockstep run does), not up to a
        # period later.
        self.subscriptions = {STATE_TOPIC: Subscription(PhysicsState, latest=True, wake=True)}
        if p.evidence == "fovea":
            self.subscriptions[SENSORY_TOPIC] = Subscription(SensoryBelief, latest=True)
        self.sensory: SensoryBelief | None = None
        self.sensory_used_t = -math.inf
        self.belief = belief_from_config(cfg)
        self.oracle = OracleEvidence(
            p.oracle_rate_hz, p.oracle_noise_m, p.oracle_dropout, p.ball_sd_m, p.oracle_seed
        )
        self.horizons = np.asarray(p.prediction_horizons_s, dtype=float)
        self.state: PhysicsState | None = None
        self.belief_t: float | None = None  # sim time the belief stands at
        self.last_evidence_t: float | None = None
        self.steps = self.blind_steps = self.clock_jumps = self.resets = 0

    def handle(self, topic: str, msg: Message) -> None:
        if topic == STATE_TOPIC and isinstance(msg, PhysicsState):
            self.state = msg
        elif topic == SENSORY_TOPIC and isinstance(msg, SensoryBelief):
            self.sensory = msg

    def evidence(self, state: PhysicsState) -> tuple[Array | None, float]:
        """The ball evidence of this step and its precision (1/m^2).

        oracle: the true position, degraded (:class:`OracleEvidence`). fovea: level 2's
        newest belief, once, when its fixation saw the ball: q(B)'s mean with precision
        2 / tr(Sigma) (one isotropic precision: the filter takes one per ball channel); a
        fixation without the ball gives none here (its negative finding already shaped
        q(B) at level 2).
        """
        if self.cfg.evidence == "oracle":
            return self.oracle(state.t, state.ball[:2]), self.oracle.precision
        s = self.sensory
        if s is None or s.t <= self.sensory_used_t or s.what[1] < SEEN_BALL_P:
            return None, self.oracle.precision
        self.sensory_used_t = s.t
        return s.ball_mean.copy(), 2.0 / max(float(np.trace(s.ball_cov)), 1e-12)

    def tick(self, t: float) -> list[Output]:
        """Step the belief up to the newest state; nothing new (or not yet dt on): nothing."""
        state = self.state
        if state is None:
            return []
        steps = self._steps_to(state.t)
        if steps == 0:
            return []
        for _ in range(steps - 1):  # states lost on the way: steps without any evidence
            self._step(math.nan, None, None, self.belief_t + self.dt)
        ball, precision = self.evidence(state)
        try:
            result = self._step(float(state.player[1]), ball, state.t, state.t, precision)
        except np.linalg.LinAlgError:  # a singular curvature: treated as a diverged belief
            result = None
        if result is None or not _sane(result):
            # A diverged belief must not reach the wire or the paddle: start afresh, hold still.
            self.resets += 1
            self.belief = belief_from_config(self._full_cfg)
            return [(CMD_TOPIC, PaddleCmd(t=state.t, vy=0.0))]
        return [
            (CMD_TOPIC, PaddleCmd(t=state.t, vy=result.action)),
            (BELIEF_TOPIC, self._belief_message(state.t, result)),
        ]

    def _steps_to(self, t: float) -> int:
        """Whole filter steps from the belief's time to t (0: not yet one dt on).

        A state up to EARLY_FRACTION of a step early counts as on time: over the bus the
        physics publishes on its wall-clock schedule in whole 2 ms steps, so states come
        8 or 12 ms apart now and then, and a strict floor would skip every early one.
        """
        if self.belief_t is None:
            return 1
        steps = math.floor((t - self.belief_t) / self.dt + EARLY_FRACTION)
        if steps > MAX_CATCHUP_STEPS:
            self.clock_jumps += 1
            return 1
        return max(steps, 0)

    def _step(
        self,
        paddle_y: float,
        ball_xy: Array | None,
        evidence_t: float | None,
        t: float,
        precision: float | None = None,
    ) -> BeliefState:
        """One filter step at sim time t with the given senses (NaN / None: not sensed)."""
        if ball_xy is not None:
            self.last_evidence_t = evidence_t
        else:
            self.blind_steps += 1
        y_star = self.tracking_target()
        result = self.belief.step(
            paddle_y,
            ball_xy,
            y_star,
            t=t,
            ball_precision=self.oracle.precision if precision is None else precision,
            action_bounds=stop_bounds(paddle_y),
        )
        self.belief_t = t
        self.steps += 1
        return result

    def tracking_target(self) -> float:
        """y* = the ball y believed for the coming step, by + dt bvy, within the paddle's
        travel (the belief stands one step behind the sample it is about to take)."""
        x = self.belief.gf.x[0]
        y = float(x[BY] + self.dt * x[BVY])
        return min(max(y, -world.PADDLE_HALF_Y), world.PADDLE_HALF_Y)

    def _belief_message(self, t: float, result: BeliefState) -> ProprioBelief:
        ball = slice(BX, BVX + 2)  # bx, by, bvx, bvy
        pred_mean, pred_cov = predict_ball(
            result.mean[ball], result.cov[ball, ball], self.horizons, self.cfg.blind_q
        )
        age = 0.0 if self.last_evidence_t is None else max(t - self.last_evidence_t, 0.0)
        return ProprioBelief(
            t=t,
            mean=result.mean,
            cov=result.cov,
            y_star=result.y_star,
            target_source="tracking",
            free_energy=result.free_energy,
            action=result.action,
            ball_seen=result.ball_seen,
            evidence_age_s=age,
            pred_t=t + self.horizons,
            pred_mean=pred_mean,
            pred_cov=pred_cov,
        )

    def extra_stats(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "blind_steps": self.blind_steps,
            "clock_jumps": self.clock_jumps,
            "resets": self.resets,
            "evidence": self.cfg.evidence,
            "oracle_samples": self.oracle.samples,
            "oracle_dropped": self.oracle.dropped,
            "believed_bounces": self.belief.bounces,
        }
