"""Cell labels from segmentation: which class a pyramid cell's triplet is about.

Every cell u = (k, row, col) summarises the 2^k x 2^k pixel block under it
(shared.geometry.cell_pixel_block). Its label z(u) in shared.world.CLASSES is decided from
the pixel counts n_z(u) of the block's segmentation labels:

1. the candidate is the object class (ball, player, opponent) with the most pixels in the
   block, ties broken by the priority ball > player > opponent (the ball is what the eye
   is for, and the smallest object, so it is the one a tie would otherwise lose);
2. the candidate labels the cell when n_z(u) >= m_k = max(1, ceil(f 4^k)), f the
   configured fraction of the block (vision.label_min_fraction); otherwise the cell is
   background.

Why f = 0 (one pixel) is the default: the table is one flat grey, so a block that holds no
object pixel has details exactly zero. With f = 0 a background cell is then exactly an
object-free block, p(null | background, u) = 1 from the data, and every non-null triplet
belongs to the object that made it. A larger f would label cells whose triplets an object
makes (an edge crossing a corner of the block) as background, and the background model
would have to explain object edges.
"""

from __future__ import annotations

import math

import numpy as np

from shared import geometry as geo
from shared.world import CLASSES

N_CLASSES = len(CLASSES)
BACKGROUND = 0
BALL = CLASSES.index("ball")
# Tie-break priority of the object classes (larger wins): ball > player > opponent.
PRIORITY = np.array([0, 3, 2, 1])


def _pixel_cell1_keys() -> np.ndarray:
    """N_CLASSES * (flat level-1 cell) of every pixel, row-major over the image."""
    rr, cc = np.meshgrid(np.arange(geo.IMAGE_HEIGHT), np.arange(geo.IMAGE_WIDTH), indexing="ij")
    row, col = geo.pixel_to_cell(rr, cc, 1)
    return (N_CLASSES * geo.cell_index(row, col, 1)).ravel().astype(np.int64)


_PIXEL_CELL1 = _pixel_cell1_keys()


def class_counts(labels: np.ndarray) -> list[np.ndarray]:
    """n_z(u) for every cell of every level: counts[k - 1] of shape (rows_k, cols_k, 4).

    Level 1 sums 2 x 2 pixels of the one-hot labels; level k sums 2 x 2 cells of level
    k - 1 (the blocks nest exactly, pixel (r, c) lying under (r >> k, c >> k)).
    """
    labels = np.asarray(labels)
    if labels.shape != (geo.IMAGE_HEIGHT, geo.IMAGE_WIDTH):
        raise ValueError(f"labels must have shape {(geo.IMAGE_HEIGHT, geo.IMAGE_WIDTH)}")
    # Level 1 by one bincount over (level-1 cell, class) keys: much cheaper than summing a
    # one-hot image; the coarser levels then sum small arrays.
    key = _PIXEL_CELL1 + labels.astype(np.int64).ravel()
    rows1, cols1 = geo.level_shape(1)
    level = np.bincount(key, minlength=rows1 * cols1 * N_CLASSES).reshape(rows1, cols1, N_CLASSES)
    counts = [level]
    for _ in range(geo.N_LEVELS - 1):
        rows, cols = level.shape[0] // 2, level.shape[1] // 2
        level = level.reshape(rows, 2, cols, 2, N_CLASSES).sum(axis=(1, 3))
        counts.append(level)
    return counts


def min_pixels(k: int, fraction: float) -> int:
    """m_k = max(1, ceil(f 4^k)): the object pixels that make a level-k cell the object's."""
    return max(1, math.ceil(fraction * (1 << (2 * k)) - 1e-9))


def label_from_counts(counts: np.ndarray, k: int, fraction: float = 0.0) -> np.ndarray:
    """z(u) for counts n_z(u) of shape (..., 4) at level k, by the rule of the module doc."""
    objects = counts[..., 1:].astype(np.int64)
    # Most pixels first, then priority: n_z * 4 + priority is ordered lexicographically.
    score = objects * 4 + PRIORITY[1:]
    winner = np.argmax(score, axis=-1) + 1
    n_winner = np.take_along_axis(objects, (winner - 1)[..., None], axis=-1)[..., 0]
    return np.where(n_winner >= min_pixels(k, fraction), winner, BACKGROUND).astype(np.uint8)


def cell_labels(labels: np.ndarray, fraction: float = 0.0) -> list[np.ndarray]:
    """Labels z(u) of every level's cells from per-pixel classes: [(rows_k, cols_k)] k = 1..5."""
    return [label_from_counts(c, k, fraction) for k, c in enumerate(class_counts(labels), start=1)]
