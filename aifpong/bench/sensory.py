"""Level 2 benchmark.

``sensory_step_ms``: one decision of the saccade MDP, wall time: the prior from a level-3
prediction integrated over the 512 cells, the paddles' classes of every block, each
block's landing probability from the eye, G over all 2560 (L, h), the choice, the
finding's likelihood ratio, the exact update by a soft outcome and the sighting for level
3 (the ball located in an h = 3 sample's Haar details, the felt paddle taken off; the
confusions are a fixed stand-in: the cost does not depend on their values).
``sensory_step_opponent_ms``: the same with the ball at the opponent's face, the costliest
case, where the locator fits the opponent's paddle beside it.

``saccade_ms``: the sim time a typical saccade of the oculomotor DEM takes, from the
target change until the eye is within half a level-3 cell of it.

The eye is the camera's own plant (services.camera.core.advance_eye: velocity command,
norm speed limit camera.eye_speed, command timeout), stepped at camera.eye_rate_hz and
driven by :class:`services.sensory.oculomotor.EyeBelief`; the figure is the mean over
:data:`TYPICAL_SACCADES`, saccades of a few cells between level-3 cell centres as level 2
makes them when following the ball. It is sim time, so it does not depend on the machine.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from shared.geometry import Cell, cell_centre_norm, cell_half_norm

Array = np.ndarray
Plant = Callable[[Array, Array, float], Array]

GRID_LEVEL = 3  # the sensory level's grid (16 x 32 cells)
# (start cell, target cell) as (row, col) on the level-3 grid: 4 and 8 cells along x,
# 4 cells along y, two diagonals (one backwards), all within 0.25..0.56 normalised units.
TYPICAL_SACCADES: tuple[tuple[tuple[int, int], tuple[int, int]], ...] = (
    ((8, 16), (8, 20)),
    ((8, 16), (8, 24)),
    ((6, 12), (10, 12)),
    ((8, 16), (11, 22)),
    ((9, 20), (7, 15)),
)


def half_cell() -> Array:
    """Half a level-3 cell in normalised units, (x, y): where a saccade has landed."""
    return cell_half_norm(GRID_LEVEL)


def cell_norm(rc: tuple[int, int]) -> Array:
    """Normalised centre of level-3 cell (row, col)."""
    return np.array(cell_centre_norm(Cell(GRID_LEVEL, *rc)), dtype=float)


def camera_plant(speed: float, timeout: float = math.inf) -> Plant:
    """plant(e, a, dt) -> e: the camera core's eye plant, one tick under command a."""
    from services.camera.core import EyeState, advance_eye
    from shared.messages import EyeCmd

    clock = [0.0]

    def plant(e: Array, a: Array, dt: float) -> Array:
        t = clock[0]
        eye = EyeState(np.asarray(e, dtype=float), np.zeros(2), 1, t)
        cmd = EyeCmd(t=t, vx=float(a[0]), vy=float(a[1]), acuity=1)
        clock[0] = t + dt
        return advance_eye(eye, cmd, t + dt, speed, timeout).e

    return plant


def saccade_times_ms(
    saccades=TYPICAL_SACCADES, speed: float = 20.0, rate_hz: float = 250.0, **belief: Any
) -> list[tuple[float, float]]:
    """(landing time (ms), overshoot (normalised units)) of each (start, target) saccade.

    The belief first fixates the start for 0.1 s (the eye at rest, the DEM settled on it),
    then the target changes; belief: keyword arguments of EyeBelief.
    """
    from services.sensory.oculomotor import EyeBelief, saccade_time

    out = []
    for start_rc, target_rc in saccades:
        start, target = cell_norm(start_rc), cell_norm(target_rc)
        eye = EyeBelief(speed_limit=speed, dt=1.0 / rate_hz, x0=start, **belief)
        for _ in range(round(0.1 * rate_hz)):
            eye.step(start, start)
        landed, overshoot = saccade_time(eye, camera_plant(speed), start, target, half_cell())
        out.append((landed * 1e3, overshoot))
    return out


def saccade_ms(speed: float = 20.0, rate_hz: float = 250.0, **belief: Any) -> float:
    """Mean landing time (ms of sim time) over the typical saccades."""
    return float(np.mean([t for t, _ in saccade_times_ms(speed=speed, rate_hz=rate_hz, **belief)]))


def sensory_step_ms(repeats: int, at_opponent: bool = False) -> float:
    """Median wall time (ms) of one MDP decision (see the module docstring): the ball in
    mid-table, or at the opponent's face (at_opponent: the costliest case)."""
    import time

    from services.sensory import mdp
    from services.sensory.core import saccade_targets
    from services.sensory.oculomotor import landing_probability, landing_time
    from shared import geometry as geo
    from shared import world
    from shared.vision.locate import BallLocator, PaddleLine

    counts = np.tile(np.eye(mdp.N_CLASSES) * 100.0 + 1.0, (mdp.N_ACUITY, 1, 1))
    model = mdp.SaccadeModel.preferring_ball(mdp.confusion_rows(counts), 3.0)
    x_edges, y_edges = geo.grid_edges_world(GRID_LEVEL)
    half = (world.PADDLE_HALF_THICKNESS, world.PADDLE_HALF_LENGTH)
    paddles = [(mdp.PLAYER, -1.3, 0.1, *half)]  # the felt paddle: the core's c(L, h)
    # At the opponent's face the locator also fits its paddle (place unknown to level 2).
    mean = np.array([1.2, 0.1]) if at_opponent else np.array([0.2, 0.1])
    cov = np.array([[0.01, 0.002], [0.002, 0.005]])
    seen = np.array([0.1, 0.8, 0.05, 0.05])
    locator = BallLocator.build()
    grey = world.Grey()
    opponent = PaddleLine(1.3, half, grey.opponent - grey.table, world.PADDLE_HALF_Y)
    cells = geo.foveal_cell_array(*geo.world_to_norm(*mean), 3)
    row, col = geo.world_to_pixel(*mean)  # the ball there, in its level-3 cell (8 x 8 px)
    coeffs = locator.predicted(cells, np.array([row]), np.array([col]))[0]
    if at_opponent:
        coeffs = coeffs + locator.rectangle(cells, (1.3, 0.05), half, opponent.contrast)
    r0, c0 = 8 * (int(row) // 8), 8 * (int(col) // 8)
    box = (r0 - 3.0, r0 + 11.0), (c0 - 3.0, c0 + 11.0)
    paddle = (np.array([-1.3, 0.1]), np.array(half), 0.45)
    targets, target_half = saccade_targets(model)  # as the core holds them
    eye = np.array(geo.world_to_norm(*mean)) + 0.05  # the eye near the ball, just off it

    def decide() -> None:
        prior = mdp.gaussian_cell_prior(mean, cov, x_edges, y_edges)
        background = mdp.paddle_classes(model, x_edges, y_edges, paddles)
        t_land = landing_time(eye, targets, target_half, 20.0, 150.0)
        p_land = landing_probability(t_land, 0.04, 1.0 / 250.0)
        L, h = mdp.choose(model.expected_free_energy(prior, background, p_land))
        model.reweigh(prior, L, h, model.likelihood_ratio(L, h, seen, background))
        others = locator.rectangle(cells, *paddle)
        locator.locate_with_evidence(cells, coeffs, *box, others, opponent)

    for _ in range(10):
        decide()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        decide()
        times.append(time.perf_counter() - start)
    return float(np.median(times)) * 1e3


def bench_sensory(cfg, quick: bool) -> dict[str, Any]:
    """{"sensory_step_ms", "sensory_step_opponent_ms", "saccade_ms"}; saccade_ms under the
    config's eye speed and rate (sim time, deterministic: quick changes nothing there)."""
    cam = cfg.camera
    repeats = 50 if quick else 500
    return {
        "sensory_step_ms": sensory_step_ms(repeats),
        "sensory_step_opponent_ms": sensory_step_ms(repeats, at_opponent=True),
        "saccade_ms": saccade_ms(speed=cam.eye_speed, rate_hz=cam.eye_rate_hz),
    }
