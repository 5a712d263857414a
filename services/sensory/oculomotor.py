"""Level 2's continuous half: the oculomotor DEM that carries the eye to a chosen location.

After spm_MDP_DEM (DESIGN.md "Level 1+2 — sensory", "Continuous oculomotor DEM"). In
normalised coordinates (shared.geometry, e in [-1, 1]^2) the generative model is::

    x' = f(x, v) + w = kappa (v - x) + w     x: eye position (2), v: attracting location (2)
    y  = g(x, v) + z = x + z                 y: eye proprioception (camera/fovea ``eye``)
    v  = eta + u_v                           eta: the target cell centre from the discrete level

with analytic Jacobians f_x = -kappa I, f_v = kappa I, g_x = I, g_v = 0, filtered by
:class:`shared.aif.continuous.GeneralizedFilter` (generalised coordinates, local
linearisation). Action (ADEM, a reflex arc): the command is an eye velocity, so it changes
the sensed velocity y', order 1 of the eye channels (dy~/da = I on that order, 0 elsewhere),
and descends free energy::

    da/dt = dF/da = -(dy~/da)' Pi_y eps_y - Pi_a a

which drives the eye to move as the belief predicts, x' = kappa (v - x) with v ~ eta. With
a long ``action_dt`` the reflex settles within a step on a = y' - eps_y' (the believed
velocity), a proportional servo toward eta. The command is clipped to the eye speed limit
by its *norm* (direction kept), exactly as the camera's plant limits it
(services.camera.core.limit_speed): a per-axis clip would turn a diagonal saccade off its
line and then the plant would rescale it anyway, so the filter would predict a motion the
eye never makes.

Continuous -> discrete (:meth:`EyeBelief.where_posterior`): Bayesian model reduction of
the posterior over the cause, q(v) = N(mu_q, S_q), against reduced priors N(eta_m, C_p)
(each candidate location m, the same covariance as the full prior N(eta, C_p))::

    dF_m = (mu_q - eta)' P_p d - 1/2 d' (P_p - P_p S_q P_p) d,   d = eta_m - eta, P_p = C_p^-1
    q(m) = softmax(ln p(m) + dF_m)

(shared.aif.link; summed over the time bins of a fixation between
:meth:`EyeBelief.start_accumulating` and :meth:`EyeBelief.stop_accumulating`).

Why the defaults (kappa = 150/s, n = 2, Pi_z = 1e8, Pi_w = 1e4, Pi_v = 1e10, s = dt / 4):

- n = 2 (position and velocity): the plant holds a velocity over each tick, so the sensed
  eye path is piecewise linear; the quadratic through 3 samples (n = 3) reads
  y' = 1.5 a(t-1) - 0.5 a(t-2), and the reflex a(t) = x' - 0.5 a(t-1) + 0.5 a(t-2) then
  has a root at -1: a sustained tick-to-tick oscillation. With n = 2,
  y' = a(t-1) exactly and the reflex is a = x' (the belief's velocity).
- The belief's velocity must follow the flow, not the sensed velocity (else action only
  confirms what the eye already does): Pi_w R_00 >> Pi_z R_11 = Pi_z 2 s^2 (1e4 >> 200).
- The believed position must follow the sense, not be dragged to the target through
  eps_x. eps_x is mostly absorbed by the believed velocity (its sensed precision is low),
  so Pi_z = 1e8 against Pi_w kappa^2 = 2.25e8 leaves a lead of about 0.02 at a target
  change; a larger kappa or Pi_w drags the believed eye well ahead of the real one and
  slows the landing.
- The cause must stay at eta through the flight (a cause drifting past eta overshoots):
  Pi_v >> Pi_w kappa^2. Its posterior then narrows by only ~2 %, but BMR reads the
  likelihood's mean exactly, and that likelihood (precision ~ Pi_w kappa^2) is sharp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from shared.aif.continuous import GeneralizedFilter
from shared.aif.link import bmr_shifted_means, posterior_over_states

Array = np.ndarray

NX = NV = NY = 2  # eye position, attracting location, sensed eye position: (nx, ny) each


@dataclass(frozen=True)
class OculomotorState:
    """One step's output: order-0 belief about the eye and the cause, and the command."""

    t: float
    eye: Array  # (2,) believed eye position x
    eye_velocity: Array  # (2,) believed eye velocity x'
    cause: Array  # (2,) posterior mean of v, the attracting location
    eta: Array  # (2,) the target (prior mean of v)
    free_energy: float
    command: Array  # (2,) eye velocity command, norm <= the speed limit
    sensed: bool  # False when the eye sense was missing or not finite


def clip_norm(a: Array, limit: float) -> Array:
    """a * min(1, limit / |a|): the norm capped, the direction kept; a NaN a gives 0."""
    if not np.isfinite(a).all():
        # An infinite component keeps its sign (the direction is still meaningful); a NaN
        # carries no direction at all.
        if np.isnan(a).any():
            return np.zeros_like(a)
        a = np.where(np.isinf(a), np.sign(a) * limit, 0.0)
    norm = math.hypot(float(a[0]), float(a[1]))
    return a * (limit / norm) if norm > limit else a.copy()


class EyeBelief:
    """The oculomotor generalised filter with its reflex (see the module docstring)."""

    def __init__(
        self,
        speed_limit: float = 20.0,
        dt: float = 1.0 / 250.0,
        kappa: float = 150.0,
        n: int = 2,
        d: int = 2,
        s: float | None = None,
        p_eye: float = 1e8,
        pw: float = 1e4,
        pv: float = 1e10,
        pa: float = 1e-4,
        action_dt: float | None = 1.0,
        blind_factor: float = 1e-2,
        x0: Array | None = None,
    ) -> None:
        """speed_limit: |a| bound (normalised units/s; config camera.eye_speed);
        dt: the step (s; 1 / camera.eye_rate_hz); kappa: the attractor's rate (1/s);
        n, d, s: embedding orders and smoothness (s = dt / 4 by default: the eye sense is
        a noiseless sampled position, its derivative orders only as precise as R says);
        p_eye: Pi_z of the eye position (normalised units^-2); pw: Pi_w of the flow;
        pv: Pi_v of the cause around eta; pa: Pi_a; action_dt: the reflex's integration
        interval per step (long: it settles within the step, see GeneralizedFilter);
        blind_factor: Pi_z multiplier on a step without a finite eye sense; x0: start.
        """
        self.speed_limit = float(speed_limit)
        self.dt = float(dt)
        self.kappa = float(kappa)
        self.blind_factor = float(blind_factor)
        self._p_eye = float(p_eye)
        # Constant Jacobians, built once (the filter caches its error blocks on their bytes).
        self._fx, self._fv = -self.kappa * np.eye(NX), self.kappa * np.eye(NX)
        self._gx, self._gv = np.eye(NY), np.zeros((NY, NV))
        effect = np.zeros((n * NY, NY))
        effect[NY : 2 * NY] = np.eye(NY)  # order 1 (velocity) of both eye channels
        x_start = np.zeros(NX) if x0 is None else np.asarray(x0, dtype=float)
        self.gf = GeneralizedFilter(
            self._flow,
            self._sense,
            NX,
            NV,
            NY,
            Pz=self._p_eye,
            Pw=pw,
            Pv=pv,
            eta=x_start,
            n=n,
            d=d,
            s=dt / 4 if s is None else s,
            dt=dt,
            x0=x_start,
            df_dx=lambda x, v: self._fx,
            df_dv=lambda x, v: self._fv,
            dg_dx=lambda x, v: self._gx,
            dg_dv=lambda x, v: self._gv,
            dy_da=effect,
            Pa=pa,
            action_dt=action_dt,
        )
        self._sensed_precision = True
        self._candidates = np.zeros((0, NV))
        self._accumulated: Array | None = None  # sum of dF_m since start_accumulating
        self.steps = 0
        self.t = 0.0

    # -- the model --------------------------------------------------------------------
    def _flow(self, x: Array, v: Array) -> Array:
        """f(x, v) = kappa (v - x)."""
        return self.kappa * (v - x)

    @staticmethod
    def _sense(x: Array, v: Array) -> Array:
        """g(x, v) = x."""
        return x

    def set_eta(self, target: Array) -> None:
        """eta = the target location (2,), the prior mean of the cause v; a non-finite
        target keeps the last one (a bad message must not fling the eye)."""
        target = np.asarray(target, dtype=float).reshape(NV)
        if np.isfinite(target).all():
            self.gf.set_eta(target)

    # -- the step -----------------------------------------------------------------------
    def _efference_prediction(self) -> Array:
        """The eye's position a step on under the last command, x + dt a (inside the
        square): the sample used when the eye sense is missing. The efference copy, not
        the belief's own x', since a is what the plant was actually told to do."""
        return np.clip(self.gf.x[0] + self.dt * self.gf.a, -1.0, 1.0)

    def _set_precision(self, sensed: bool) -> None:
        """Pi_z = p_eye, times blind_factor for a step whose sample is only a prediction."""
        if sensed != self._sensed_precision:
            p = self._p_eye if sensed else self._p_eye * self.blind_factor
            self.gf.set_sensory_precision(p)
            self._sensed_precision = sensed

    def step(
        self, eye_sensed: Array, target: Array, t: float | None = None
    ) -> tuple[Array, OculomotorState]:
        """One eye tick: sample e (2,), target eta (2,) -> (command velocity (2,), belief).

        A missing or non-finite e is not sensed: the sample is the efference prediction,
        with Pi_z lowered by blind_factor. The command is a = -dF/da clipped to the speed
        limit by its norm and written back into the filter (so the reflex never winds up
        beyond what the plant can do); it is never NaN.
        """
        e = None if eye_sensed is None else np.asarray(eye_sensed, dtype=float).reshape(-1)
        sensed = e is not None and e.shape == (NY,) and bool(np.isfinite(e).all())
        y = e if sensed else self._efference_prediction()
        self.set_eta(target)
        self._set_precision(sensed)
        self.gf.step(y)
        a = clip_norm(self.gf.action(), self.speed_limit)
        self.gf.a[:] = a
        if not np.isfinite(self.gf.x).all() or not np.isfinite(self.gf.v).all():
            self._reset_belief(y)
        if self._accumulated is not None:
            self._accumulated = self._accumulated + self._dF(self._candidates)
        self.steps += 1
        self.t = self.steps * self.dt if t is None else float(t)
        return a.copy(), self._state(a, sensed)

    def _reset_belief(self, y: Array) -> None:
        """A belief gone non-finite restarts at rest at the last sample (never expected;
        a guard so that a numerical accident cannot stop the eye for good)."""
        self.gf.x[:] = 0.0
        self.gf.x[0] = y
        self.gf.v[:] = self.gf.eta
        self.gf.a[:] = 0.0

    def _state(self, a: Array, sensed: bool) -> OculomotorState:
        gf = self.gf
        return OculomotorState(
            t=self.t,
            eye=gf.x[0].copy(),
            eye_velocity=gf.x[1].copy() if gf.n > 1 else np.zeros(NX),
            cause=gf.v[0].copy(),
            eta=gf.eta[0].copy(),
            free_energy=gf.F,
            command=a.copy(),
            sensed=sensed,
        )

    # -- continuous -> discrete ---------------------------------------------------------
    def _dF(self, candidates: Array) -> Array:
        """dF_m of this step (DESIGN's shifted-mean BMR), (m,)."""
        qE, qC, pE, pC = self.gf.cause_moments()
        return bmr_shifted_means(qE, qC, pE, pC, candidates)

    def where_posterior(self, candidates: Array, log_prior: Array | None = None) -> Array:
        """q(m) = softmax(ln p(m) + dF_m) over candidate locations eta_m (m, 2).

        dF_m = (mu_q - eta)' P_p d - 1/2 d' (P_p - P_p S_q P_p) d, d = eta_m - eta, from
        the cause's order-0 posterior N(mu_q, S_q) and prior N(eta, P_p^-1) of the last
        step (``gf.cause_moments()``): reduced priors N(eta_m, P_p^-1), the full prior's
        covariance at each candidate's mean. log_prior: ln p(m), uniform by default.
        Between :meth:`start_accumulating` and now, dF_m is the sum over those steps.
        """
        candidates = np.asarray(candidates, dtype=float).reshape(-1, NV)
        qE, qC, pE, pC = self.gf.cause_moments()
        accumulated = None
        if self._accumulated is not None and self._accumulated.shape[0] == candidates.shape[0]:
            # The sum already holds this step's dF_m: add nothing twice.
            accumulated = self._accumulated - self._dF(candidates)
        q, _ = posterior_over_states(
            qE, qC, pE, pC, candidates, log_prior=log_prior, accumulated=accumulated
        )
        return q

    def start_accumulating(self, candidates: Array) -> None:
        """Sum dF_m over the coming steps (the time bins of one fixation).

        Start it at the landing: in flight, a speed-limited eye's cause evidence points
        to x + x' / kappa (where the eye would be heading at its limited speed), not to
        eta, so summing over the flight would smear q(m) along the path.
        """
        self._candidates = np.asarray(candidates, dtype=float).reshape(-1, NV)
        self._accumulated = np.zeros(self._candidates.shape[0])

    def stop_accumulating(self) -> None:
        self._accumulated = None


def landing_time(
    start: Array, centres: Array, half: Array, speed_limit: float, kappa: float
) -> Array:
    """Time (s) for the eye at ``start`` to come within ``half`` per axis of each target
    centre c (..., 2) under the servo the DEM's reflex carries out, x' = clip_norm(kappa (c
    - x), V): a straight line at speed min(V, kappa r), r the distance left.

    Along u = d / D (d = c - start, D = |d|) the eye is inside once r <= r_in = min_i
    half_i / |u_i| (no time when D <= r_in). With r* = V / kappa (where the speed limit lets
    go):

        t = (D - max(r_in, r*)) / V  [if D > r*]  +  ln(min(D, r*) / r_in) / kappa  [if r_in < r*].

    The landing of the filter driving the camera's plant, a whole number of ticks, lies
    within about a tick of this time, from the cell to the 4 x 4 block, short saccades
    and long."""
    d = np.asarray(centres, dtype=float) - np.asarray(start, dtype=float)
    D = np.hypot(d[..., 0], d[..., 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.where(np.abs(d) > 0.0, np.asarray(half) * D[..., None] / np.abs(d), np.inf)
    r_in = np.minimum(reach.min(axis=-1), D)
    r_star = speed_limit / kappa
    flight = np.maximum(D - np.maximum(r_in, r_star), 0.0) / speed_limit
    with np.errstate(divide="ignore", invalid="ignore"):
        settle = np.where(
            r_in < r_star, np.log(np.minimum(D, r_star) / np.maximum(r_in, 1e-12)) / kappa, 0.0
        )
    return np.where(r_in >= D, 0.0, flight + np.maximum(settle, 0.0))


def landing_probability(t_land: Array, available: float, tick: float) -> Array:
    """p(the eye lands and a sample is taken inside the block within the fixation) =
    Phi((T - tick - t_land) / tick): T the time available (the fixation), a tick for the
    sample after the landing, the landing itself known to about a tick (landing_time)."""
    return ndtr((available - tick - np.asarray(t_land)) / tick)


def saccade_time(
    belief: EyeBelief,
    plant,
    start: Array,
    target: Array,
    tolerance: Array,
    max_s: float = 0.5,
    settle_s: float = 0.05,
) -> tuple[float, float]:
    """(time to land within ``tolerance`` per axis of ``target`` (s), overshoot past it).

    plant(e, a, dt) -> e: the eye under command a for dt. Starts from an eye at rest at
    ``start``; landing is the first tick within tolerance (inf if never within max_s). The
    overshoot is the largest signed excursion beyond the target along the saccade's
    direction, over the flight and settle_s after landing (0 if it never passes it).
    """
    start, target = np.asarray(start, dtype=float), np.asarray(target, dtype=float)
    direction = (target - start) / max(float(np.linalg.norm(target - start)), 1e-12)
    e, t, landed, overshoot = start.copy(), 0.0, math.inf, 0.0
    while t < max_s and t < landed + settle_s:
        a, _ = belief.step(e, target)
        e = plant(e, a, belief.dt)
        t += belief.dt
        overshoot = max(overshoot, float((e - target) @ direction))
        if landed == math.inf and np.all(np.abs(e - target) <= tolerance):
            landed = t
    return landed, overshoot
