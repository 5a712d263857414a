"""Level 3's ball under the game's rules, compiled: the flight, the walls, the paddles and
the crossing of :mod:`services.proprio.ball`, as numba kernels over (m, P).

These are the inner loops of level 3 (each step flies the belief once per horizon of level
2's predictions, once for the predicted crossing, and again for the outcome followed
beside it), a few dozen flops on 4 x 4 matrices each, less than numpy's cost of a call.
The arithmetic is the one ``ball`` documents, written element by element:

- flight over tau: m' = F m, P' = F P F' + Q(tau), F = [[I, tau I], [0, I]],
  Q = q [[tau^3/3 I, tau^2/2 I], [tau^2/2 I, tau I]] (F P F' expanded: F only adds tau
  times the velocity rows and columns to the position ones);
- a reflection at x_axis = line: m_axis -> 2 line - m_axis, v_axis -> -d v_axis, P -> P o
  J J' (J = 1 but -1 at the position's axis and -d at its velocity's);
- the rules' events (walls, the two paddle lines) as :func:`next_turn` finds them, and
  the Kalman update by a position sighting (:func:`kalman`, :func:`innovation`).

The rules travel as a float vector (:data:`RULE_FIELDS`, ``ball.Rules.vector``); the
paddle sides as ints (:data:`NO_SIDE`, :data:`PLAYER`, :data:`OPPONENT`). Compiled on first
use and cached beside this file (or in ``NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba.core.registry import CPUDispatcher as Dispatcher

Array = np.ndarray

# The rules' vector: Rules' fields in this order; flags as 0.0 / 1.0, player_returns
# -1.0 for "when the paddle covers the ball".
RULE_FIELDS = (
    "wall_h",
    "player_line",
    "opponent_line",
    "reach",
    "end_reach",
    "deflected_sd",
    "player_returns",
    "opponent_returns",
    "opponent_aim_sd",
    "opponent_deflects",
)
WALL_H, PLAYER_LINE, OPPONENT_LINE, REACH, END_REACH, DEFLECTED_SD = range(6)
PLAYER_RETURNS, OPPONENT_RETURNS, OPPONENT_AIM_SD, OPPONENT_DEFLECTS = range(6, 10)
NO_SIDE, PLAYER, OPPONENT = 0, 1, 2

_jit = numba.njit(cache=True, nogil=True)


@_jit
def flight(m: Array, P: Array, tau: float, q: float) -> tuple[Array, Array]:
    """m -> F m, P -> F P F' + Q(tau): tau seconds of straight flight."""
    out_m = np.empty(4)
    out_m[0] = m[0] + tau * m[2]
    out_m[1] = m[1] + tau * m[3]
    out_m[2] = m[2]
    out_m[3] = m[3]
    FP = np.empty((4, 4))
    for j in range(4):
        FP[0, j] = P[0, j] + tau * P[2, j]
        FP[1, j] = P[1, j] + tau * P[3, j]
        FP[2, j] = P[2, j]
        FP[3, j] = P[3, j]
    out = np.empty((4, 4))
    for i in range(4):
        out[i, 0] = FP[i, 0] + tau * FP[i, 2]
        out[i, 1] = FP[i, 1] + tau * FP[i, 3]
        out[i, 2] = FP[i, 2]
        out[i, 3] = FP[i, 3]
    a, b, c = q * tau**3 / 3.0, q * tau**2 / 2.0, q * tau
    out[0, 0] += a
    out[1, 1] += a
    out[0, 2] += b
    out[2, 0] += b
    out[1, 3] += b
    out[3, 1] += b
    out[2, 2] += c
    out[3, 3] += c
    return out_m, out


@_jit
def mirror(m: Array, P: Array, axis: int, line: float, damp: float) -> tuple[Array, Array]:
    """Reflect at the line x_axis = line: position mirrored, velocity -damp times itself."""
    out_m = m.copy()
    out_m[axis] = 2.0 * line - m[axis]
    out_m[axis + 2] = -damp * m[axis + 2]
    J = np.ones(4)
    J[axis] = -1.0
    J[axis + 2] = -damp
    out = np.empty((4, 4))
    for i in range(4):
        for j in range(4):
            out[i, j] = P[i, j] * (J[i] * J[j])
    return out_m, out


@_jit
def deflected(m: Array, P: Array, sd: float) -> tuple[Array, Array]:
    """The ball deflected along a paddle's face: vx' ~ N(0, sd^2) independent of the rest,
    vy' ~ N(vy, P_vy + sd^2) (see ``ball._deflected``)."""
    out_m, out = m.copy(), P.copy()
    out_m[2] = 0.0
    for k in range(4):
        out[2, k] = 0.0
        out[k, 2] = 0.0
    out[2, 2] = sd * sd
    out[3, 3] += sd * sd
    return out_m, out


@_jit
def ndtr(x: float) -> float:
    """Phi(x), the standard normal's cumulative: 1/2 erfc(-x / sqrt 2), through erf near 0
    (where erfc would lose digits to the 1/2 it is subtracted from)."""
    z = x / math.sqrt(2.0)
    if abs(z) < 1.0 / math.sqrt(2.0):
        return 0.5 + 0.5 * math.erf(z)
    y = 0.5 * math.erfc(abs(z))
    return 1.0 - y if z > 0.0 else y


@_jit
def share_beyond(mu: float, s: float, inner: float, reach: float) -> float:
    """p(|d| > inner | |d| <= reach) for d ~ N(mu, s^2) (1 when the reach holds none)."""
    s = max(s, 1e-6)
    covered = ndtr((reach - mu) / s) - ndtr((-reach - mu) / s)
    if covered < 1e-12:  # the mean alone said it covers; the edge is where it would meet
        return 1.0
    within = ndtr((inner - mu) / s) - ndtr((-inner - mu) / s)
    return min(max(1.0 - within / covered, 0.0), 1.0)


@_jit
def next_turn(
    m: Array, r: Array, paddle_y: float, horizon: float, contact_m: float
) -> tuple[bool, float, int, float, bool, int]:
    """The first event within horizon: (found, time, axis, line, reflects, side).

    Walls always reflect (side NO_SIDE; a ball already past a wall moving out, as the
    compliant contact allows, turns at once). At the player's line the ball reflects when
    the paddle at paddle_y covers its y there (or as the player_returns rule says), at
    the opponent's as opponent_returns says (a ball seen just past it, within contact_m,
    is still at the contact); a paddle line is an event either way, so the other outcome
    can be followed beside."""
    x, y, vx, vy = m[0], m[1], m[2], m[3]
    found, t, axis, line, reflects, side = False, 0.0, 0, 0.0, False, NO_SIDE
    h = r[WALL_H]
    if vy > 0 and y < h:
        found, t, axis, line, reflects = True, (h - y) / vy, 1, h, True
    elif vy < 0 and y > -h:
        found, t, axis, line, reflects = True, (-h - y) / vy, 1, -h, True
    elif abs(y) >= h and vy * y > 0:  # past the line moving out (compliant contact)
        found, t, axis, line, reflects = True, 0.0, 1, math.copysign(h, y), True
    player, opponent = r[PLAYER_LINE], r[OPPONENT_LINE]
    opponent_returns = r[OPPONENT_RETURNS] != 0.0
    if vx < 0 and x > player:
        t_line = (player - x) / vx
        covered = abs(y + vy * t_line - paddle_y) <= r[REACH]
        rule = r[PLAYER_RETURNS]
        returns = covered if rule < 0.0 else rule > 0.0
        if not found or t_line < t:
            found, t, axis, line, reflects, side = True, t_line, 0, player, returns, PLAYER
    elif vx > 0 and (x < opponent or (opponent_returns and x < opponent + contact_m)):
        t_line = max((opponent - x) / vx, 0.0)
        if not found or t_line < t:
            found, t, axis, line, reflects = True, t_line, 0, opponent, opponent_returns
            side = OPPONENT
    if found and t > horizon:
        found = False
    return found, t, axis, line, reflects, side


@_jit
def turn(
    m: Array,
    P: Array,
    axis: int,
    line: float,
    side: int,
    r: Array,
    paddle_y: float,
    hit_var: float,
    corner_var: float,
    restitution: float,
) -> tuple[Array, Array]:
    """One reflection under the rules at its time (see ``ball._turn``): walls specular,
    paddles with restitution e and hit_var (plus, by the chance of a hit at the face's end,
    corner_var) added to each velocity's variance, or the ball deflected along the
    opponent's face under its ``opponent_deflects`` rule."""
    if side == OPPONENT and r[OPPONENT_DEFLECTS] != 0.0:
        return deflected(m, P, r[DEFLECTED_SD])
    added = 0.0
    if axis == 0:
        added = hit_var
        if side == PLAYER and corner_var > 0.0:
            s = math.sqrt(max(P[1, 1], 1e-12))
            added += share_beyond(m[1] - paddle_y, s, r[END_REACH], r[REACH]) * corner_var
        elif side == OPPONENT and corner_var > 0.0:
            added += share_beyond(0.0, r[OPPONENT_AIM_SD], r[END_REACH], r[REACH]) * corner_var
    out_m, out = mirror(m, P, axis, line, 1.0 if axis == 1 else restitution)
    out[2, 2] += added
    out[3, 3] += added
    return out_m, out


@_jit
def propagate(
    m: Array,
    P: Array,
    tau: float,
    q: float,
    r: Array,
    paddle_y: float,
    hit_var: float,
    corner_var: float,
    restitution: float,
    contact_m: float,
    max_reflections: int,
) -> tuple[Array, Array, int, int, Array, Array]:
    """tau seconds under the rules (see ``ball.propagate``): (m, P, reflections, paddle
    events n, their sides (n,), whether each reflected (n,))."""
    sides = np.zeros(max_reflections, dtype=np.int64)
    reflected = np.zeros(max_reflections, dtype=np.bool_)
    turns, events = 0, 0
    # Own copies under new names: the arguments may be read-only (one type), these not.
    mm, PP = m.copy(), P.copy()
    while turns + events < max_reflections:
        found, t, axis, line, reflects, side = next_turn(mm, r, paddle_y, tau, contact_m)
        if not found:
            break
        mm, PP = flight(mm, PP, t, q)
        tau -= t
        if side != NO_SIDE:
            sides[events] = side
            reflected[events] = reflects
            events += 1
        if not reflects:
            continue
        mm, PP = turn(mm, PP, axis, line, side, r, paddle_y, hit_var, corner_var, restitution)
        turns += 1
    mm, PP = flight(mm, PP, max(tau, 0.0), q)
    return mm, PP, turns, events, sides[:events], reflected[:events]


@_jit
def ahead(
    m: Array,
    P: Array,
    horizons: Array,
    q: float,
    r: Array,
    paddle_y: float,
    hit_var: float,
    corner_var: float,
    restitution: float,
    contact_m: float,
    max_reflections: int,
) -> tuple[Array, Array]:
    """The position's moments tau ahead for each horizon, each by :func:`propagate` from
    (m, P): (k, 2) means and (k, 2, 2) covariances."""
    k = len(horizons)
    means, covs = np.empty((k, 2)), np.empty((k, 2, 2))
    for i in range(k):
        out_m, out, _, _, _, _ = propagate(
            m, P, horizons[i], q, r, paddle_y, hit_var, corner_var, restitution, contact_m,
            max_reflections,
        )  # fmt: skip
        means[i, 0], means[i, 1] = out_m[0], out_m[1]
        for a in range(2):
            for b in range(2):
                covs[i, a, b] = out[a, b]
    return means, covs


@_jit
def crossing(
    m: Array,
    P: Array,
    q: float,
    r: Array,
    hit_var: float,
    horizon: float,
    corner_var: float,
    restitution: float,
    contact_m: float,
    max_turns: int,
) -> tuple[bool, float, float, float]:
    """The next arrival at the player's line (see ``ball.crossing``): (found, y, var(y_c),
    dt), var(y_c) = P_yy - 2 (vy / vx) P_xy + (vy / vx)^2 P_xx at the line's time."""
    rules = r.copy()
    rules[PLAYER_RETURNS] = 0.0
    rules[OPPONENT_DEFLECTS] = 0.0
    elapsed = 0.0
    mm, PP = m.copy(), P.copy()  # as in propagate
    for _ in range(max_turns):
        found, t, axis, line, reflects, side = next_turn(
            mm, rules, math.inf, horizon - elapsed, contact_m
        )
        if not found:
            return False, 0.0, 0.0, 0.0
        mm, PP = flight(mm, PP, t, q)
        elapsed += t
        if side == PLAYER:
            ratio = mm[3] / mm[2]
            var = PP[1, 1] - 2.0 * ratio * PP[0, 1] + ratio * ratio * PP[0, 0]
            return True, mm[1], max(var, 0.0), elapsed
        if not reflects:
            return False, 0.0, 0.0, 0.0
        mm, PP = turn(mm, PP, axis, line, side, rules, math.inf, hit_var, corner_var, restitution)
    return False, 0.0, 0.0, 0.0


@_jit
def innovation(m: Array, P: Array, z: Array, R: Array) -> tuple[float, float]:
    """A position sighting z ~ N(H m, S), H = [I, 0], S = H P H' + R: (nu' S^-1 nu,
    ln det S), nu = z - H m (S 2 x 2, inverted in closed form)."""
    s00, s01 = P[0, 0] + R[0, 0], P[0, 1] + R[0, 1]
    s10, s11 = P[1, 0] + R[1, 0], P[1, 1] + R[1, 1]
    det = s00 * s11 - s01 * s10
    n0, n1 = z[0] - m[0], z[1] - m[1]
    d2 = (n0 * (s11 * n0 - s01 * n1) + n1 * (s00 * n1 - s10 * n0)) / det
    return d2, math.log(abs(det))


@_jit
def kalman(m: Array, P: Array, z: Array, R: Array) -> tuple[Array, Array]:
    """The Kalman update by a position sighting z with covariance R, H = [I, 0]:
    K = P H' S^-1, S = H P H' + R; m + K (z - H m), (I - K H) P (I - K H)' + K R K'
    (Joseph's form, which keeps P symmetric and positive)."""
    s00, s01 = P[0, 0] + R[0, 0], P[0, 1] + R[0, 1]
    s10, s11 = P[1, 0] + R[1, 0], P[1, 1] + R[1, 1]
    det = s00 * s11 - s01 * s10
    i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
    K = np.empty((4, 2))
    for i in range(4):
        K[i, 0] = P[i, 0] * i00 + P[i, 1] * i10
        K[i, 1] = P[i, 0] * i01 + P[i, 1] * i11
    n0, n1 = z[0] - m[0], z[1] - m[1]
    out_m = np.empty(4)
    for i in range(4):
        out_m[i] = m[i] + (K[i, 0] * n0 + K[i, 1] * n1)
    A = np.eye(4)  # I - K H: K fills H's two columns
    for i in range(4):
        A[i, 0] -= K[i, 0]
        A[i, 1] -= K[i, 1]
    AP = _product(A, P)
    out = _product_t(AP, A)
    for i in range(4):
        for j in range(4):
            out[i, j] += K[i, 0] * (R[0, 0] * K[j, 0] + R[0, 1] * K[j, 1]) + K[i, 1] * (
                R[1, 0] * K[j, 0] + R[1, 1] * K[j, 1]
            )
    return out_m, out


@_jit
def _product(A: Array, B: Array) -> Array:
    """A B for 4 x 4 matrices."""
    out = np.zeros((4, 4))
    for i in range(4):
        for k in range(4):
            a = A[i, k]
            for j in range(4):
                out[i, j] += a * B[k, j]
    return out


@_jit
def _product_t(A: Array, B: Array) -> Array:
    """A B' for 4 x 4 matrices."""
    out = np.zeros((4, 4))
    for i in range(4):
        for j in range(4):
            total = 0.0
            for k in range(4):
                total += A[i, k] * B[j, k]
            out[i, j] = total
    return out


def warm() -> int:
    """Compile (or load from the cache) every kernel for the types level 3 calls them
    with; returns how many are compiled. The docker image runs it at build time
    (``python -m services.proprio.ballistics``), so no service compiles at its start."""
    m, P, z, R = np.zeros(4), np.eye(4), np.zeros(2), np.eye(2)
    rules = np.array([0.5, -1.0, 1.0, 0.1, 0.08, 1.0, -1.0, 1.0, 0.0, 0.0])
    rules.flags.writeable = False  # as Rules.vector hands it over: a type of its own
    propagate(m, P, 0.1, 1.0, rules, 0.0, 0.0, 0.0, 0.9, 0.03, 8)
    ahead(m, P, np.array([0.1]), 1.0, rules, 0.0, 0.0, 0.0, 0.9, 0.03, 8)
    crossing(m, P, 1.0, rules, 0.0, 1.0, 0.0, 0.9, 0.03, 8)
    kalman(m, P, z, R)
    innovation(m, P, z, R)
    flight(m, P, 0.1, 1.0)
    mirror(m, P, 0, 0.0, 1.0)
    deflected(m, P, 1.0)
    share_beyond(0.0, 1.0, 0.5, 1.0)
    ndtr(0.0)
    next_turn(m, rules, 0.0, 1.0, 0.03)
    turn(m, P, 0, 0.0, PLAYER, rules, 0.0, 0.0, 0.0, 0.9)
    _product_t(_product(P, P), P)
    # Called directly, each has its own signature (a kernel loaded from the cache holds
    # the kernels it calls compiled inside it, and theirs stay empty until called).
    kernels = [value for value in globals().values() if isinstance(value, Dispatcher)]
    return sum(1 for kernel in kernels if kernel.signatures)


if __name__ == "__main__":
    print(f"ballistics: {warm()} kernels compiled")
