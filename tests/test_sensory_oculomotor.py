"""Level 2's oculomotor DEM (services.sensory.oculomotor) driving the camera's real eye plant.

The plant is services.camera.core.advance_eye (velocity command, norm speed limit
camera.eye_speed = 20 normalised units/s, command timeout), one tick per 1 / 250 s, through
aifpong.bench.sensory.camera_plant. Saccades go between level-3 cell centres, as level 2
chooses them; "landed" is within half a level-3 cell per axis (1/32 along x, 1/16 along y).

Measured with the defaults (kappa 150/s, n = 2, Pi_z 1e8, Pi_w 1e4, Pi_v 1e10): 0.5 along
x lands in 28 ms, 1.5 along x in 76 ms, 0.5 along y in 24 ms, the diagonals (0.375, 0.375)
in 28 ms and (1.5, 1.5) in 108 ms; the speed limit alone needs (|d| - tolerance) / 20 per
saccade (23, 73, 22, 25, 105 ms), so the DEM's servo costs about one to two ticks. No
overshoot was measured (0.0 along the saccade's direction).
"""

from __future__ import annotations

import numpy as np
import pytest

from aifpong.bench.sensory import (
    TYPICAL_SACCADES,
    bench_sensory,
    camera_plant,
    cell_norm,
    half_cell,
    saccade_ms,
    saccade_times_ms,
)
from services.sensory.oculomotor import (
    EyeBelief,
    clip_norm,
    landing_probability,
    landing_time,
    saccade_time,
)
from shared.geometry import cell_index, grid_centres_norm, norm_to_cell

SPEED = 20.0  # camera.eye_speed
DT = 1.0 / 250.0  # 1 / camera.eye_rate_hz
# Landing may take this much longer than the speed limit's own minimum |d| / SPEED.
SLACK_MS = 10.0
# Overshoot bound past the target along the saccade: a quarter of a level-3 cell along x.
MAX_OVERSHOOT = 0.25 * 2.0 / 32
CENTRES = grid_centres_norm(3)


def fixated(start: np.ndarray) -> EyeBelief:
    """A belief that has fixated ``start`` for 0.1 s with the eye at rest there."""
    eye = EyeBelief(speed_limit=SPEED, dt=DT, x0=start)
    for _ in range(25):
        eye.step(start, start)
    return eye


def fly(eye: EyeBelief, e: np.ndarray, target: np.ndarray, seconds: float, senses=None):
    """Run the loop for ``seconds``; return the eye path (ticks, 2) and commands (ticks, 2).

    senses(k, e) -> what the belief is given at tick k (default the true e).
    """
    plant = camera_plant(SPEED)
    path, commands = [], []
    for k in range(round(seconds / DT)):
        a, _ = eye.step(e if senses is None else senses(k, e), target)
        commands.append(a)
        e = plant(e, a, DT)
        path.append(e)
    return np.array(path), np.array(commands)


def landing_ms(path: np.ndarray, target: np.ndarray) -> float:
    inside = np.all(np.abs(path - target) <= half_cell(), axis=1)
    return (int(np.argmax(inside)) + 1) * DT * 1e3 if inside.any() else np.inf


@pytest.mark.parametrize(
    ("start_rc", "target_rc"),
    [
        ((8, 16), (8, 24)),  # 0.5 along x
        ((8, 4), (8, 28)),  # 1.5 along x
        ((6, 12), (10, 12)),  # 0.5 along y
        ((8, 16), (11, 22)),  # diagonal (0.375, -0.375)
        ((2, 4), (14, 28)),  # diagonal (1.5, -1.5)
        ((9, 20), (7, 15)),  # backwards (-0.31, 0.25)
    ],
)
def test_saccade_lands_within_half_a_cell_fast_straight_and_without_overshoot(
    start_rc, target_rc
) -> None:
    """Within SLACK_MS of the speed limit's minimum, overshoot < MAX_OVERSHOOT, the path
    straight (norm clipping keeps the direction), then still at the target to 1e-3."""
    start, target = cell_norm(start_rc), cell_norm(target_rc)
    path, commands = fly(fixated(start), start.copy(), target, 0.2)
    d = target - start
    distance = float(np.linalg.norm(d))
    assert landing_ms(path, target) <= distance / SPEED * 1e3 + SLACK_MS
    direction = d / distance
    assert float(np.max((path - target) @ direction)) < MAX_OVERSHOOT
    lateral = (path - start) - np.outer((path - start) @ direction, direction)
    assert float(np.max(np.linalg.norm(lateral, axis=1))) < 1e-3
    assert np.all(np.linalg.norm(commands, axis=1) <= SPEED * (1 + 1e-12))
    np.testing.assert_allclose(path[-10:], np.tile(target, (10, 1)), atol=1e-3)


def eye_cell(e: np.ndarray) -> int:
    return int(cell_index(*norm_to_cell(e[0], e[1], 3), 3))


def test_where_posterior_peaks_at_the_landing_cell_and_moves_with_the_target() -> None:
    """BMR of the cause's posterior against all 512 cell centres: after each fixation q(m)
    peaks (> 0.99) at the cell the eye is in, which is the target's; a new target moves it
    there; summing dF_m over the fixation's ticks (after the landing) agrees."""
    e = cell_norm((8, 16))
    eye = fixated(e)
    for target_rc in [(8, 16), (3, 25), (12, 5), (12, 6)]:
        target = cell_norm(target_rc)
        path, _ = fly(eye, e, target, 0.08)
        eye.start_accumulating(CENTRES)  # the fixation's ticks, after the landing
        path, _ = fly(eye, path[-1], target, 0.04)
        e = path[-1]
        q = eye.where_posterior(CENTRES)
        want = int(cell_index(*target_rc, 3))
        assert eye_cell(e) == want
        assert int(np.argmax(q)) == want and q[want] > 0.99
        assert np.isclose(q.sum(), 1.0)
        assert int(np.argmax(eye.where_posterior(CENTRES))) == want
        eye.stop_accumulating()


def test_where_posterior_before_the_eye_moves_is_not_the_new_target() -> None:
    """Right after the target changes the eye has not landed: the posterior over where is
    not yet at the target's cell (it reports where the eye is heading now, not the prior)."""
    start, target = cell_norm((8, 4)), cell_norm((8, 28))
    eye = fixated(start)
    eye.step(start, target)
    q = eye.where_posterior(CENTRES)
    assert int(np.argmax(q)) != int(cell_index(8, 28, 3))


@pytest.mark.parametrize("bad", [np.nan, np.inf, None])
def test_bad_eye_senses_never_give_a_nan_or_over_limit_command(bad) -> None:
    """The eye sense missing (NaN, inf or None) for 60 ms mid-saccade: every command is
    finite and within the speed limit; once the senses return the eye still lands."""
    start, target = cell_norm((8, 8)), cell_norm((4, 24))

    def senses(k, e):
        if 3 <= k < 18:
            return None if bad is None else np.array([bad, e[1]])
        return e

    path, commands = fly(fixated(start), start.copy(), target, 0.3, senses)
    assert np.all(np.isfinite(commands))
    assert np.all(np.linalg.norm(commands, axis=1) <= SPEED * (1 + 1e-12))
    np.testing.assert_allclose(path[-1], target, atol=1e-3)


def test_all_nan_senses_and_target_for_long_keep_the_command_finite_and_limited() -> None:
    """NaN eye and NaN target for 2 s: the target keeps its last value, the commands stay
    finite and limited, the plant inside the field."""
    start, target = cell_norm((8, 16)), cell_norm((0, 0))
    eye = fixated(start)
    eye.step(start, target)
    nan = np.full(2, np.nan)
    for _ in range(500):
        a, state = eye.step(nan, nan)
        assert np.all(np.isfinite(a)) and np.linalg.norm(a) <= SPEED * (1 + 1e-12)
        assert not state.sensed
    np.testing.assert_allclose(eye.gf.eta[0], target)


def test_clip_norm_keeps_the_direction_and_removes_nan() -> None:
    np.testing.assert_allclose(clip_norm(np.array([30.0, 40.0]), 20.0), [12.0, 16.0])
    np.testing.assert_allclose(clip_norm(np.array([3.0, -4.0]), 20.0), [3.0, -4.0])
    np.testing.assert_allclose(clip_norm(np.array([np.inf, 0.0]), 20.0), [20.0, 0.0])
    np.testing.assert_allclose(clip_norm(np.array([np.nan, 1.0]), 20.0), [0.0, 0.0])


def test_typical_saccades_take_under_40_ms_of_sim_time(cfg) -> None:
    """saccade_ms, the benchmark key: the mean over TYPICAL_SACCADES (measured 23.2 ms:
    16, 28, 24, 28, 20 ms) is under the project's 40 ms; none overshoots."""
    times = saccade_times_ms()
    assert len(times) == len(TYPICAL_SACCADES)
    assert all(overshoot < MAX_OVERSHOOT for _, overshoot in times)
    assert saccade_ms() < 40.0
    out = bench_sensory(cfg, quick=True)
    assert {"saccade_ms", "sensory_step_ms"} <= set(out) and out["saccade_ms"] < 40.0


@pytest.mark.parametrize("size", [1, 2, 4])
def test_landing_time_is_the_filter_and_plant_s_landing_within_a_tick(size: int) -> None:
    """oculomotor.landing_time (the servo min(V, kappa r) along the line) against the DEM
    and the camera's plant, from rest, 15 random saccades each into a block of size x size
    level-3 cells (the acuities' blocks): within one eye tick (the simulation lands on whole
    ticks; measured -2.7 to +3.7 ms)."""
    rng = np.random.default_rng(size)
    half = size * half_cell()
    for _ in range(15):
        start, target = rng.uniform(-0.9, 0.9, 2), rng.uniform(-0.9, 0.9, 2)
        eye = EyeBelief(speed_limit=SPEED, dt=DT, x0=start)
        for _ in range(25):
            eye.step(start, start)
        landed, _ = saccade_time(eye, camera_plant(SPEED), start, target, half)
        want = landing_time(start, target, half, SPEED, eye.kappa)
        assert abs(landed - float(want)) <= DT + 1e-9, (start, target, landed, want)


def test_a_target_inside_the_block_needs_no_time_and_a_far_one_is_not_reached() -> None:
    """Already within the block: 0 s, p_land about 1; across the table (1.8 units) at 20
    units/s: over 0.08 s, p_land about 0 within a 40 ms fixation."""
    half = 4 * half_cell()
    t = landing_time(np.zeros(2), np.array([[0.05, 0.1], [1.8, 0.0]]), half, SPEED, 150.0)
    assert t[0] == 0.0 and t[1] > 0.08
    p = landing_probability(t, 0.04, DT)
    assert p[0] > 0.99 and p[1] < 1e-6
