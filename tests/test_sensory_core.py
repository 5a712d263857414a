"""Levels 1+2's core in the closed loop with the real world, camera and weak models (a
small model trained on the real pipeline), under the lockstep scheduler."""

from __future__ import annotations

import numpy as np
import pytest

from aifpong.sim import Lockstep
from services.camera.core import CameraCore
from services.physics.core import PhysicsCore
from services.proprio.core import ProprioCore
from services.sensory.core import SensoryCore, block_centre
from services.sensory.mdp import BALL
from shared import geometry as geo
from shared.config import Config
from shared.messages import EyeCmd, Message, PhysicsState, SensoryBelief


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
    cells), from 0.1 s on every fixation recognises the ball, and q(B)'s mean lies
    within 1.5 cells (0.14 m) of it. (Known defect: that mean drifts, 0.11 m by 0.24 s,
    because level 3 learns a velocity from the noisy differences of level 2's evidence and
    its prediction pulls level 2's prior along: see CHANGELOG.)"""
    _, _, said = rest_run
    resting = [m for _, m in said if isinstance(m, SensoryBelief) and 0.1 <= m.t <= 0.3]
    truth = next(m for _, m in said if isinstance(m, PhysicsState)).ball[:2]
    assert resting
    for b in resting:
        assert np.argmax(b.what) == BALL
        assert np.hypot(*(b.ball_mean - truth)) < 0.14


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
