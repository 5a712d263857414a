"""Levels 1+2's core in the closed loop with the real world, camera and weak models (a
small model trained on the real pipeline), under the lockstep scheduler."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from aifpong.lockstep import Lockstep
from services.camera.core import CameraCore
from services.physics.core import PhysicsCore
from services.proprio.core import ProprioCore
from services.sensory.core import (
    GRID_LEVEL,
    PADDLE_FINDING_NATS,
    SensoryCore,
    block_centre,
    predicted_at,
)
from services.sensory.mdp import BALL, OPPONENT
from shared import geometry as geo
from shared import world
from shared.config import Config
from shared.messages import EyeCmd, Fovea, Message, PhysicsState, ProprioBelief, SensoryBelief
from shared.vision import wavelets


@pytest.fixture(scope="module")
def rest_run(small_vision_model):
    """Physics, camera, sensory and proprio (fovea evidence) for the serve delay (0.3 s,
    the ball resting at the centre) plus 0.2 s: everything each core published."""
    from shared.config import load_config

    cfg = load_config(overrides=["proprio.evidence='fovea'"])
    model, _ = small_vision_model
    sensory = SensoryCore(cfg, model)
    said: list[tuple[str, Message]] = []
    cores = [PhysicsCore(cfg), CameraCore(cfg), sensory, ProprioCore(cfg)]
    Lockstep(cores, taps=[lambda topic, msg: said.append((topic, msg))]).run(lambda: False, 0.5)
    return cfg, sensory, said


def test_a_decision_every_fixation_and_eye_commands_at_the_eye_rate(rest_run) -> None:
    cfg, sensory, said = rest_run
    beliefs = [m for topic, m in said if isinstance(m, SensoryBelief)]
    commands = [m for topic, m in said if isinstance(m, EyeCmd)]
    assert len(beliefs) == pytest.approx(0.5 * cfg.sensory.mdp_rate_hz, abs=1)
    assert len(commands) == pytest.approx(0.5 * cfg.sensory.rate_hz, abs=2)
    assert max(np.hypot(c.vx, c.vy) for c in commands) <= cfg.camera.eye_speed + 1e-9
    for b in beliefs:
        assert b.q_ball.sum() == pytest.approx(1.0, abs=1e-4)
        assert np.isfinite(b.ball_mean).all() and np.linalg.eigvalsh(b.ball_cov).min() > 0
    # The eye lands (a sample at the chosen acuity inside the chosen block) almost always.
    assert sensory.landings >= 0.9 * (sensory.fixations - 1)


def test_the_resting_ball_is_found_and_kept_in_view(rest_run) -> None:
    """While the ball rests at the centre (until 0.3 s; it straddles the four central
    cells), from 0.1 s on every fixation recognises the ball, and the sighting it sends
    level 3 (the ball located from the sample's Haar details) holds it within its stated
    spread (Mahalanobis d^2 under 11.8, 99.7 %) and within 0.2 m (this small model's
    choices are coarse looks here, each seeing a quarter of the ball on the corner of four
    32 px cells, and saying so with a wide spread; which of the four it looks at is a
    near-tie; fine looks: tests/test_vision_locate)."""
    _, _, said = rest_run
    resting = [m for _, m in said if isinstance(m, SensoryBelief) and 0.1 <= m.t <= 0.3]
    truth = next(m for _, m in said if isinstance(m, PhysicsState)).ball[:2]
    assert resting
    errors = []
    for b in resting:
        assert np.argmax(b.what) == BALL and b.sample_t <= b.t
        # The block looked at holds the ball (its centre on the block's corner), and the
        # finding weighs for it being there.
        assert np.all(b.block_lo - 1e-9 <= truth) and np.all(truth <= b.block_hi + 1e-9)
        assert b.block_ratio > 1.0
        e = b.ball_mean - truth
        assert float(e @ np.linalg.solve(b.ball_cov, e)) < 11.8
        errors.append(np.hypot(*e))
    assert max(errors) < 0.2


def prediction(
    t: float, pred_t: np.ndarray, pred_mean: np.ndarray, pred_cov: np.ndarray
) -> ProprioBelief:
    """A level-3 belief at t whose ball predictions at the times pred_t are N(pred_mean,
    pred_cov) (the rest of it at rest)."""
    return ProprioBelief(
        t=t,
        mean=np.zeros(8),
        cov=np.eye(8),
        y_star=0.0,
        target_source="prediction",
        free_energy=0.0,
        action=0.0,
        ball_seen=True,
        evidence_age_s=0.0,
        pred_t=np.asarray(pred_t, dtype=float),
        pred_mean=np.asarray(pred_mean, dtype=float),
        pred_cov=np.asarray(pred_cov, dtype=float),
    )


def test_level_three_prediction_is_read_between_its_horizons() -> None:
    """predicted_at interpolates linearly between the bracketing horizons and holds the
    nearest one outside them."""
    p = prediction(1.0, [1.02, 1.04], [[0.0, 0.0], [0.2, -0.1]], [np.eye(2), 3 * np.eye(2)])
    mean, cov = predicted_at(p, 1.035)
    assert mean == pytest.approx([0.15, -0.075]) and cov == pytest.approx(2.5 * np.eye(2))
    assert predicted_at(p, 0.9)[0] == pytest.approx([0.0, 0.0])
    assert predicted_at(p, 2.0)[1] == pytest.approx(3 * np.eye(2))


@pytest.mark.parametrize("opponent_sd", [0.35, 0.02])
def test_a_look_that_reads_background_where_the_opponent_is_only_guessed_counts(
    cfg: Config, small_vision_model, opponent_sd: float
) -> None:
    """Level 3's oy at 0, with the player's paddle felt at y 0.3. Known only as loosely
    as its prior (sd 0.35 m), the opponent is not assumed there: a look at the block round
    the opponent's line at y 0 that reads background is a negative finding. Known (sd 2
    cm, from sightings), its block is foreseen to read "opponent", as the player's paddle's
    is: background there is all but impossible either way. (Level 2 once took the guess
    for the opponent's place: background read there had ratio 1, and a search looked at
    that block for seconds.)"""
    sensory = SensoryCore(cfg, small_vision_model[0])
    mean = np.zeros(8)
    mean[4] = 0.3  # the player's paddle, felt
    cov = np.eye(8) * 1e-4
    cov[6, 6] = opponent_sd**2
    sensory.prediction = ProprioBelief(
        t=1.0, mean=mean, cov=cov, y_star=0.3, target_source="tracking",
        free_energy=0.0, action=0.0, ball_seen=True, evidence_age_s=0.0,
        pred_t=np.array([1.02]), pred_mean=np.zeros((1, 2)), pred_cov=np.eye(2)[None],
    )  # fmt: skip
    background = sensory._paddle_classes()
    empty = np.array([1.0, 0.0, 0.0, 0.0])
    m = sensory.model
    for h in (3, 4, 5):
        opponent_block = next(
            L for L in range(m.n_cells) if m.in_block(geo_cell(cfg.physics.opponent_x, 0.0), L, h)
        )
        player_block = next(
            L for L in range(m.n_cells) if m.in_block(geo_cell(cfg.physics.player_x, 0.3), L, h)
        )
        ratio = m.likelihood_ratio(opponent_block, h, empty, background)
        assert ratio < 0.05 if opponent_sd > 0.1 else ratio > 0.5
        assert m.likelihood_ratio(player_block, h, empty, background) > 0.5


def test_a_sample_called_a_paddle_weighs_the_ball_by_the_locators_bayes_factor(
    cfg: Config, small_vision_model
) -> None:
    """The weak models give a block to its largest object, so "paddle" says nothing of the
    ball; the locator's ln B does: the finding's ratio is exp(ln B), floored at
    exp(-PADDLE_FINDING_NATS) and capped where the ball counts as seen beside the paddle.
    Without a usable ln B (no sample could be located) the weak models' ratio stands."""
    sensory = SensoryCore(cfg, small_vision_model[0])
    sensory.landed = np.eye(4)[OPPONENT]
    L, h = 100, 5
    assert sensory._finding_ratio(L, h, -1.6, None) == pytest.approx(math.exp(-1.6))
    assert sensory._finding_ratio(L, h, -40.0, None) == pytest.approx(
        math.exp(-PADDLE_FINDING_NATS)
    )
    assert sensory._finding_ratio(L, h, 2.0, None) == pytest.approx(math.exp(2.0))
    weak = sensory.model.likelihood_ratio(L, h, sensory.landed, None)
    assert sensory._finding_ratio(L, h, -math.inf, None) == pytest.approx(weak)
    # A background reading keeps the weak models' ratio whatever ln B says.
    sensory.landed = np.eye(4)[0]
    assert sensory._finding_ratio(L, h, -1.6, None) == pytest.approx(
        sensory.model.likelihood_ratio(L, h, sensory.landed, None)
    )


def geo_cell(x: float, y: float) -> int:
    """The flat level-3 cell holding world point (x, y)."""
    row, col = geo.norm_to_cell(*geo.world_to_norm(x, y), 3)
    return int(row) * geo.level_shape(3)[1] + int(col)


def test_block_centres_are_the_level_h_cells_under_the_eye(cfg: Config, small_vision_model) -> None:
    sensory = SensoryCore(cfg, small_vision_model[0])
    L = 5 * 32 + 9  # row 5, col 9
    assert block_centre(sensory.model, L, 2) == pytest.approx(geo.grid_centres_norm(3)[L])
    level4 = geo.cell_centre_norm(geo.Cell(4, 2, 4))  # the level-4 cell holding it
    assert block_centre(sensory.model, L, 4) == pytest.approx(level4)
    level5 = geo.cell_centre_norm(geo.Cell(5, 1, 2))
    assert block_centre(sensory.model, L, 5) == pytest.approx(level5)


def test_a_model_without_confusions_is_refused(cfg: Config, small_vision_model) -> None:
    model = small_vision_model[0]
    saved = model.confusion
    try:
        model.confusion = {}
        with pytest.raises(ValueError, match="no acuity confusions"):
            SensoryCore(cfg, model)
    finally:
        model.confusion = saved


def test_a_ball_level_three_has_lost_is_searched_for_across_the_table(small_vision_model) -> None:
    """The serve replaced by a ball at rest off the centre, where level 3 (which believes
    the serve) does not look: level 3 loses it and predicts it anywhere in play (a
    Gaussian at the centre, sd about 0.84 m x 0.42 m, which level 2 takes as the play
    area's uniform). Level 2's looks then spread over the table, each prior taking that
    prediction once, times the blocks found empty, and find the ball within 2 s. (Raising
    the prediction to a power over the fixations kept the looks in the middle: on the code
    before, the ball was not found.)"""
    from shared.config import load_config

    cfg = load_config(overrides=["proprio.evidence='fovea'"])
    physics, proprio = PhysicsCore(cfg), ProprioCore(cfg)
    sensory = SensoryCore(cfg, small_vision_model[0])
    said: list[SensoryBelief] = []
    tap = lambda topic, msg: said.append(msg) if isinstance(msg, SensoryBelief) else None  # noqa: E731
    sched = Lockstep([physics, CameraCore(cfg), sensory, proprio], taps=[tap])
    sched.run(lambda: physics.in_play, 1.0)
    ball = np.array([1.05, -0.5])
    d, lay = physics.data, physics.layout
    d.qpos[lay.ball_x], d.qpos[lay.ball_y] = ball
    d.qvel[:] = 0.0
    mujoco.mj_forward(physics.model, d)
    placed_t = sched.t
    said.clear()
    sched.run(lambda: False, placed_t + 2.5)

    def holds_ball(b: SensoryBelief) -> bool:
        inside = np.all(b.block_lo - 1e-9 <= ball) and np.all(ball <= b.block_hi + 1e-9)
        return bool(inside and np.argmax(b.what) == BALL)

    found = next((b for b in said if holds_ball(b)), None)
    assert proprio.ball.searches >= 1  # level 3 did lose it and searched the table
    assert found is not None and found.t - placed_t < 2.0
    # Found, level 3 holds it again: its belief ends within 0.1 m of the ball.
    assert np.hypot(*(proprio.ball.m[:2] - ball)) < 0.1


def test_a_ball_in_the_samples_coarser_cells_is_seen_outside_the_empty_block(
    cfg: Config, small_vision_model
) -> None:
    """A fine look at an empty cell whose level-4 and 5 cells hold the ball (traced: 10 of
    102 background readings, the ball 2-7 cm outside the block): the block is still found
    empty (ratio below 1), but the sample saw the ball, and level 3 gets it as a sighting
    (what = ball) located over the sample's coarsest cell, within a few cm."""
    from shared.vision.render import FrameRenderer

    sensory = SensoryCore(cfg, small_vision_model[0])
    ball = np.array([0.33, 0.23])
    row, col = (int(v) for v in geo.world_to_cell(*ball, 3))
    block_col = col + 1 if (col + 1) // 4 == col // 4 else col - 1  # same level-5 cell
    L, h = row * sensory.model.cols + block_col, 3
    model = world.build_model(cfg.physics, cfg.opponent)
    data = mujoco.MjData(model)
    renderer = FrameRenderer(model)
    try:
        p = cfg.physics
        world.set_pose(
            model, data, world.Layout.of(model), p.player_x, np.array([*ball, 0.0, 0.0]),
            np.array([p.player_x, 0.0, 0.0, 0.0]), np.array([p.opponent_x, 0.0, 0.0, 0.0]),
        )  # fmt: skip
        pyr = wavelets.pyramid(renderer.grey(data))
    finally:
        renderer.close()
    eye = block_centre(sensory.model, L, h)
    cells, coeffs = wavelets.foveal_sample(pyr, float(eye[0]), float(eye[1]), h)
    sensory.fixation, sensory.fixation_t, sensory.target = (L, h), 0.0, eye
    sensory.handle(
        "camera/fovea",
        Fovea(
            t=0.02, eye=eye, eye_velocity=np.zeros(2), acuity=h, cells=cells,
            coeffs=coeffs.astype(np.float32), frame_t=0.02,
        ),
    )  # fmt: skip
    assert np.argmax(sensory.landed) == 0  # the weak models read the block: background
    out = [m for _, m in sensory._decide(0.04) if isinstance(m, SensoryBelief)]
    assert sensory.peripheral == 1 and len(out) == 1
    b = out[0]
    assert np.argmax(b.what) == BALL and b.block_ratio < 1.0
    assert not np.all((b.block_lo <= ball) & (ball <= b.block_hi))
    assert np.hypot(*(b.ball_mean - ball)) < 0.04


def test_the_eye_filter_s_cached_exponentials_move_the_eye_as_the_recomputed_ones(
    cfg: Config,
) -> None:
    """The shipped oculomotor filter on the camera's plant, saccades between cell centres
    with every 11th eye sense missing (the blind Pi_z): eye path, commands and beliefs with
    the cached linearisation equal those recomputed every step to 1e-9 relative, from 4
    phi-matrices (the step's and the action's J, sensed and blind) instead of 2
    exponentials per tick."""
    from aifpong.bench.sensory import camera_plant
    from services.sensory.oculomotor import EyeBelief

    targets = geo.grid_centres_norm(GRID_LEVEL)[[0, 37, 12, 63, 5]]

    def run(cache: bool) -> tuple[np.ndarray, EyeBelief]:
        eye = EyeBelief(
            speed_limit=cfg.camera.eye_speed,
            dt=1.0 / cfg.sensory.rate_hz,
            kappa=cfg.sensory.eye_kappa,
        )
        eye.gf.cache = cache
        plant, e, out = camera_plant(cfg.camera.eye_speed), np.zeros(2), []
        for k in range(250):
            a, s = eye.step(None if k % 11 == 4 else e, targets[k // 50])
            e = plant(e, a, eye.dt)
            out.append(np.concatenate([e, a, s.eye, s.eye_velocity, s.cause, [s.free_energy]]))
        return np.array(out), eye

    cached, eye = run(True)
    plain, _ = run(False)
    phi = eye.gf.phi_cache
    assert (phi.misses, phi.hits, phi.computed) == (8, 492, 4)
    assert np.abs(np.diff(cached[:, :2], axis=0)).max() > 0.01  # the eye did travel
    assert np.all(np.abs(cached - plain) <= 1e-9 * np.abs(plain).max(axis=0))


def test_a_look_s_place_information_is_what_its_quadrant_tells(
    cfg: Config, small_vision_model
) -> None:
    """I_h = sum over x, y of 1/2 ln(1 + var / s_h^2) against level 3's prediction: a
    prediction as uncertain as a sample's own finding gives ln 2 per axis; finer looks
    tell more; none without a fresh prediction or with place_information off; the sd of
    an h = 5 sample's place is the quadrant's, 5.4 cm (about what the locator gives)."""
    import dataclasses

    from services.sensory.core import PLACE_VAR_M2

    sensory = SensoryCore(cfg, small_vision_model[0])
    assert sensory._place_information(1.0) is None  # no prediction yet
    sd5 = math.sqrt(PLACE_VAR_M2[4])
    assert 0.050 < sd5 < 0.058
    var = PLACE_VAR_M2[2]
    cov = np.diag([var, 4.0 * var])
    sensory.prediction = prediction(1.0, [1.02, 1.08, 1.16], np.zeros((3, 2)), [cov] * 3)
    got = sensory._place_information(1.0)
    assert got[2] == pytest.approx(0.5 * math.log(2.0) + 0.5 * math.log(5.0))
    assert np.all(np.diff(got) < 0)  # finer looks place the ball better
    assert sensory._place_information(1.0 + 10.0) is None  # the prediction went stale
    off = dataclasses.replace(
        cfg, sensory=dataclasses.replace(cfg.sensory, place_information=False)
    )
    quiet = SensoryCore(off, small_vision_model[0])
    quiet.prediction = sensory.prediction
    assert quiet._place_information(1.0) is None
