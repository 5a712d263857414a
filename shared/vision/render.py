"""The retina's renderer: grey frames and per-pixel class labels of the world model.

A thin wrapper over ``mujoco.Renderer`` at the camera's 128 x 256 (height x width), looking
through the world's orthographic top-down camera "top" (shared.world), so image row 0 is the
far wall y = +FIELD_HALF_Y and column 0 the player's end x = -FIELD_HALF_X
(shared.geometry owns that mapping; this module only produces the images).

Rendering runs on EGL: ``MUJOCO_GL=egl`` is set by the ``shared`` package, which Python
imports (as this module's parent) before the ``import mujoco`` below. An EGL context belongs
to the thread that made it: create a FrameRenderer, and call it, in one thread only.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from shared import geometry as geo
from shared.world import Layout

CAMERA = "top"
# Effects that cost time (shadows ~40x the frame time) and add nothing to a flat grey scene.
_FLAGS_OFF = (
    mujoco.mjtRndFlag.mjRND_SHADOW,
    mujoco.mjtRndFlag.mjRND_REFLECTION,
    mujoco.mjtRndFlag.mjRND_SKYBOX,
    mujoco.mjtRndFlag.mjRND_FOG,
    mujoco.mjtRndFlag.mjRND_HAZE,
)
# As a plain int: comparing an array with the pybind enum itself goes element by element
# through Python (~35 ms a frame instead of ~0.1 ms).
_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)
# ITU-R BT.601 luma weights over 8-bit RGB, folded with the 1/255 scaling to [0, 1].
_LUMA = np.array([0.299, 0.587, 0.114]) / 255.0


def grey_from_rgb(rgb: np.ndarray) -> np.ndarray:
    """Luminance I = (0.299 R + 0.587 G + 0.114 B) / 255 in [0, 1], float64 (H, W)."""
    return np.clip(rgb @ _LUMA, 0.0, 1.0)


def grey_to_uint8(grey: np.ndarray) -> np.ndarray:
    """8-bit grey round(255 I) of an image I in [0, 1] (the Frame message's image)."""
    return np.rint(np.clip(grey, 0.0, 1.0) * 255.0).astype(np.uint8)


def labels_from_segmentation(seg: np.ndarray, geom_class: np.ndarray) -> np.ndarray:
    """Class z(r, c) in shared.world.CLASSES of each pixel of a segmentation render.

    seg[..., 0] is the object id and seg[..., 1] its mjtObj type; a geom maps through
    ``geom_class`` (Layout.geom_class), anything else (no object: id -1) is background 0.
    """
    objid, objtype = seg[..., 0], seg[..., 1]
    is_geom = (objtype == _GEOM) & (objid >= 0) & (objid < len(geom_class))
    labels = np.zeros(objid.shape, dtype=np.uint8)
    labels[is_geom] = geom_class[objid[is_geom]]
    return labels


class FrameRenderer:
    """Grey frames and segmentation labels of an MjData pose, seen by camera "top".

    The segmentation renderer is a second mujoco.Renderer made on first use, so a camera
    that never asks for labels never pays for it (and never toggles modes per frame).
    """

    def __init__(self, model: mujoco.MjModel, camera: str = CAMERA) -> None:
        self.model = model
        self.camera = camera
        self.geom_class = Layout.of(model).geom_class
        self._rgb = mujoco.Renderer(model, geo.IMAGE_HEIGHT, geo.IMAGE_WIDTH)
        self._seg: mujoco.Renderer | None = None
        self.renders = 0
        self.render_s = 0.0  # wall seconds spent in grey renders (a health figure only)

    def _draw(self, renderer: mujoco.Renderer, data: mujoco.MjData) -> np.ndarray:
        renderer.update_scene(data, camera=self.camera)
        for flag in _FLAGS_OFF:
            renderer.scene.flags[flag] = False
        return renderer.render()

    def rgb(self, data: mujoco.MjData) -> np.ndarray:
        """The 8-bit RGB image (128, 256, 3) of the pose in ``data``."""
        start = time.perf_counter()
        image = self._draw(self._rgb, data)
        self.render_s += time.perf_counter() - start
        self.renders += 1
        return image

    def grey(self, data: mujoco.MjData) -> np.ndarray:
        """The grey image I (128, 256), float64 in [0, 1], of the pose in ``data``."""
        return grey_from_rgb(self.rgb(data))

    def labels(self, data: mujoco.MjData) -> np.ndarray:
        """Per-pixel class indices (128, 256) uint8: 0 background, 1 ball, 2 player, 3 opp."""
        if self._seg is None:
            self._seg = mujoco.Renderer(self.model, geo.IMAGE_HEIGHT, geo.IMAGE_WIDTH)
            self._seg.enable_segmentation_rendering()
        return labels_from_segmentation(self._draw(self._seg, data), self.geom_class)

    @property
    def render_ms(self) -> float:
        """Mean wall time of a grey render in ms (0 before the first)."""
        return 1e3 * self.render_s / self.renders if self.renders else 0.0

    def close(self) -> None:
        """Free the GL contexts (mujoco.Renderer.close is idempotent, so this is too)."""
        for renderer in (self._rgb, self._seg):
            if renderer is not None:
                renderer.close()
        self._seg = None
