"""Cell labels: pixel counts per block, the dominant-class rule, and a real render."""

from __future__ import annotations

import numpy as np
import pytest

from shared import geometry as geo
from shared.vision import labels as lab

BALL, PLAYER, OPPONENT = 1, 2, 3


def _blank() -> np.ndarray:
    return np.zeros((geo.IMAGE_HEIGHT, geo.IMAGE_WIDTH), dtype=np.uint8)


def test_class_counts_match_a_direct_block_sum() -> None:
    labels = np.random.default_rng(3).integers(0, 4, (geo.IMAGE_HEIGHT, geo.IMAGE_WIDTH))
    counts = lab.class_counts(labels.astype(np.uint8))
    for k in range(1, geo.N_LEVELS + 1):
        rows, cols = geo.level_shape(k)
        for row, col in [(0, 0), (rows - 1, cols - 1), (rows // 2, cols // 3)]:
            block = labels[geo.cell_pixel_block(geo.Cell(k, row, col))]
            expected = np.bincount(block.ravel(), minlength=4)
            assert counts[k - 1][row, col].tolist() == expected.tolist()
        assert counts[k - 1].sum() == geo.IMAGE_HEIGHT * geo.IMAGE_WIDTH


def test_background_image_labels_every_cell_background() -> None:
    for z in lab.cell_labels(_blank()):
        assert not z.any()


def test_one_object_pixel_labels_the_block_by_default() -> None:
    img = _blank()
    img[37, 101] = BALL
    per_level = lab.cell_labels(img)
    for k, z in enumerate(per_level, start=1):
        assert z[37 >> k, 101 >> k] == BALL
        assert z.sum() == BALL  # only that cell


def test_min_fraction_raises_the_pixel_threshold() -> None:
    assert lab.min_pixels(1, 0.0) == 1
    assert lab.min_pixels(5, 0.0) == 1
    assert lab.min_pixels(2, 0.25) == 4  # a quarter of 16 pixels
    assert lab.min_pixels(5, 1 / 64) == 16
    counts = np.zeros((1, 1, 4), dtype=int)
    counts[..., BALL] = 3
    assert lab.label_from_counts(counts, 2, 0.25)[0, 0] == 0  # 3 < 4: background
    counts[..., BALL] = 4
    assert lab.label_from_counts(counts, 2, 0.25)[0, 0] == BALL


@pytest.mark.parametrize(
    ("ball", "player", "opponent", "winner"),
    [
        (5, 5, 0, BALL),  # tie: ball > player
        (0, 7, 7, PLAYER),  # tie: player > opponent
        (5, 5, 5, BALL),
        (3, 9, 0, PLAYER),  # most pixels win over priority
        (0, 2, 9, OPPONENT),
        (0, 0, 0, 0),
    ],
)
def test_shared_blocks_go_to_the_most_pixels_then_priority(
    ball: int, player: int, opponent: int, winner: int
) -> None:
    counts = np.array([[[40, ball, player, opponent]]])
    assert lab.label_from_counts(counts, 3)[0, 0] == winner


def test_real_render_labels_the_ball_cells(cfg) -> None:
    import mujoco

    from shared import world
    from shared.vision.render import FrameRenderer

    model = world.build_model(cfg.physics, cfg.opponent)
    data = mujoco.MjData(model)
    layout = world.Layout.of(model)
    renderer = FrameRenderer(model)
    try:
        ball = np.array([0.31, 0.22])
        world.set_pose(
            model, data, layout, cfg.physics.player_x, ball, np.array([-1.3, -0.4]), np.zeros(2)
        )
        per_level = lab.cell_labels(renderer.labels(data))
    finally:
        renderer.close()
    for k, z in enumerate(per_level, start=1):
        row, col = geo.world_to_cell(ball[0], ball[1], k)
        assert z[int(row), int(col)] == BALL, k
        # The player's paddle lies along x = -1.3: its cells are the player's.
        prow, pcol = geo.world_to_cell(-1.3, -0.4, k)
        assert z[int(prow), int(pcol)] == PLAYER, k
        assert set(np.unique(z)) <= {0, BALL, PLAYER, OPPONENT}
