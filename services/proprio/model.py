"""Level 3's generative model of the game: flow f, observation g and their Jacobians.

Hidden states x (8, world metres and m/s), one hidden cause v = [y*] (the player's target)::

    x = [bx, by, bvx, bvy, py, pvy, oy, ovy]   ball, player paddle, opponent paddle

Flow x' = f(x, v), linear::

    bx'  = bvx,  by' = bvy          ballistic ball (no friction, no gravity: a top-down table)
    bvx' = 0,    bvy' = 0           hits are not modelled: a hit is a surprise that the
                                    sensory prediction error corrects
    py'  = pvy
    pvy' = lam (kappa (y* - py) - pvy)     player paddle attracted to the cause y*
    oy'  = ovy
    ovy' = -lam_o (kappa_o oy + ovy)      opponent paddle (not felt): damped, at rest at 0

Walls: reflection at the bounce (:meth:`GameModel.reflect`), not a force in f. When the
believed ball centre passes the wall line |by| = h = FIELD_HALF_Y - BALL_RADIUS moving
out, the generalised ball state is mirrored: by -> 2 h sign(by) - by, and every order of
motion of by and bvy changes sign. Why not a smooth stiff restoring force in f: the
filter descends dF/du on prediction errors linearised at order 0, and a stiff force gives
eps_x of bvy' a Jacobian of thousands in by; without ball evidence the belief then finds
it cheaper to stop the ball short of the wall than to reverse its velocity, and sticks
there until a sighting comes. Mirroring keeps f linear (its Jacobians constant), is exact
for a specular bounce, and agrees with the intercept baseline's wall folding. The opponent
is not in g (below), so the filter's belief about it is its prior; it is not coupled to
the ball, so its flow error can never pull the ball's belief. What level 3 publishes about
the opponent is its track (:mod:`.opponent`, from level 2's sightings and the opponent's
policy), as the ball's is its evidence embedding.

Observation y = g(x, v) = [py, bx, by]: own paddle y (proprioception) and ball position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared import world

Array = np.ndarray

NX, NV, NY = 8, 1, 3
BX, BY, BVX, BVY, PY, PVY, OY, OVY = range(NX)
# Observation channels, in g's order.
OBS_PADDLE, OBS_BX, OBS_BY = range(NY)
BALL_OBS = (OBS_BX, OBS_BY)


@dataclass(frozen=True)
class GameModel:
    """Parameters of f and g (see the module docstring for the equations).

    wall_h: h (m), the ball centre's wall line; lam, kappa (1/s):
    the player paddle's velocity relaxation and position gain toward y*; lam_o, kappa_o the
    opponent's toward the centre.
    """

    wall_h: float = world.BALL_HALF_Y
    lam: float = 20.0
    kappa: float = 8.0
    lam_o: float = 10.0
    kappa_o: float = 5.0

    # -- f and its Jacobians --------------------------------------------------------------
    def f(self, x: Array, v: Array) -> Array:
        """x' = f(x, v)."""
        y_star = v[0]
        out = np.empty(NX)
        out[BX], out[BY] = x[BVX], x[BVY]
        out[BVX] = out[BVY] = 0.0
        out[PY] = x[PVY]
        out[PVY] = self.lam * (self.kappa * (y_star - x[PY]) - x[PVY])
        out[OY] = x[OVY]
        out[OVY] = -self.lam_o * (self.kappa_o * x[OY] + x[OVY])
        return out

    def df_dx(self, x: Array, v: Array) -> Array:
        """df/dx (NX, NX)."""
        J = np.zeros((NX, NX))
        J[BX, BVX] = J[BY, BVY] = J[PY, PVY] = J[OY, OVY] = 1.0
        J[PVY, PY], J[PVY, PVY] = -self.lam * self.kappa, -self.lam
        J[OVY, OY], J[OVY, OVY] = -self.lam_o * self.kappa_o, -self.lam_o
        return J

    def df_dv(self, x: Array, v: Array) -> Array:
        """df/dv (NX, NV): y* enters pvy' only, with gain lam kappa."""
        J = np.zeros((NX, NV))
        J[PVY, 0] = self.lam * self.kappa
        return J

    # -- g and its Jacobians --------------------------------------------------------------
    @staticmethod
    def g(x: Array, v: Array) -> Array:
        """y = g(x, v) = [py, bx, by]."""
        return np.array([x[PY], x[BX], x[BY]])

    @staticmethod
    def dg_dx(x: Array, v: Array) -> Array:
        """dg/dx (NY, NX): a selection matrix."""
        J = np.zeros((NY, NX))
        J[OBS_PADDLE, PY] = J[OBS_BX, BX] = J[OBS_BY, BY] = 1.0
        return J

    @staticmethod
    def dg_dv(x: Array, v: Array) -> Array:
        """dg/dv = 0: the target is never sensed directly."""
        return np.zeros((NY, NV))

    # -- the walls ------------------------------------------------------------------------
    def reflect(self, x: Array) -> bool:
        """Mirror the generalised ball state x~ (n, NX) in place if it is leaving past a wall.

        by -> 2 h sign(by) - by at order 0, every higher order of by and every order of bvy
        negated (the mirror image of the motion). Only when bvy points out of the field: a
        ball already turned inward (the evidence of MuJoCo's compliant contact, which lets
        the centre a few mm past h) is left to the prediction errors, so the belief never
        chatters between the two images. Returns whether a reflection happened.
        """
        by, h = float(x[0, BY]), self.wall_h
        side = 1.0 if by > 0 else -1.0
        if abs(by) <= h or x[0, BVY] * side <= 0.0:
            return False
        x[0, BY] = 2.0 * h * side - by
        x[1:, BY] *= -1.0
        x[:, BVY] *= -1.0
        return True
