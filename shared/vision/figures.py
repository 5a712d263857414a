"""Figures of the retina and its weak models (matplotlib, Agg backend, PNG files).

Like the seed's Figure 1 (the frame, one level's diagonal details, the reconstruction by
inverse transform, the 5-level decomposition as the classic square mosaic) and Figure 2
(every level's H, V, D coefficients), plus maps of what the models learned per level: the
class prior p(z | u) and the Bernoulli null probability p_{z,u}, for the ball and each
paddle. Every figure has a fixed size in pixels, FIGSIZE[name] x DPI.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: never a display

import matplotlib.pyplot as plt
import numpy as np
import pywt

from shared import geometry as geo
from shared.vision import wavelets
from shared.world import CLASSES

DPI = 100
# (width, height) in inches; the PNG is (width * DPI, height * DPI) pixels.
FIGSIZE = {
    "figure1": (12.0, 7.0),
    "figure2": (12.0, 12.0),
    "presence": (16.0, 8.0),
    "bernoulli": (16.0, 8.0),
}
DETAIL_NAMES = ("horizontal H", "vertical V", "diagonal D")


def image_size(name: str) -> tuple[int, int]:
    """(width, height) in pixels of figure ``name``."""
    w, h = FIGSIZE[name]
    return round(w * DPI), round(h * DPI)


def _extent_world() -> list[float]:
    """imshow extent in world metres: x from -FIELD_HALF_X (left) to +, y from - (bottom)."""
    return [-geo.FIELD_HALF_X, geo.FIELD_HALF_X, -geo.FIELD_HALF_Y, geo.FIELD_HALF_Y]


def _world_axes(ax: plt.Axes) -> None:
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _mosaic(pyr: wavelets.HaarPyramid) -> tuple[np.ndarray, list]:
    """The classic square layout of a 5-level decomposition, each block scaled to [-1, 1],
    and the slices of its blocks (for drawing their borders).

    Details are divided by their level's largest |coefficient| so every level is visible
    (their raw range grows as 2^k); the approximation A_5 is scaled to [0, 1].
    """
    approx = pyr.approx / max(np.abs(pyr.approx).max(), 1e-12)
    coeffs: list = [approx]
    for k in range(geo.N_LEVELS, 0, -1):
        d = pyr.detail(k)
        scale = max(np.abs(d).max(), 1e-12)
        coeffs.append(tuple(d[i] / scale for i in range(3)))
    array, slices = pywt.coeffs_to_array(coeffs)
    blocks = [slices[0]] + [s for level in slices[1:] for s in level.values()]
    return array, blocks


def _draw_mosaic(fig: plt.Figure, ax: plt.Axes, pyr: wavelets.HaarPyramid) -> None:
    """|coefficients|^(1/2) of the mosaic (the square root lifts faint levels), block borders."""
    array, blocks = _mosaic(pyr)
    im = ax.imshow(np.sqrt(np.abs(array)), cmap="magma", vmin=0, vmax=1)
    for rows, cols in blocks:
        r0, c0 = rows.start or 0, cols.start or 0
        ax.add_patch(
            plt.Rectangle(
                (c0 - 0.5, r0 - 0.5),
                cols.stop - c0,
                rows.stop - r0,
                fill=False,
                edgecolor="0.6",
                linewidth=0.6,
            )
        )
    ax.set_title("decomposition to 5 levels: A5 and (H, V, D) per level")
    ax.set_xlabel("column (coefficient array)")
    ax.set_ylabel("row")
    fig.colorbar(im, ax=ax, label="sqrt(|coefficient| / level max)")


def _save(fig: plt.Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)  # no bbox "tight": the pixel size stays as stated
    plt.close(fig)
    return path


def figure1(grey: np.ndarray, pyr: wavelets.HaarPyramid, path: Path, level: int = 3) -> Path:
    """Frame, D at ``level``, reconstruction W^-1(W(I)) and the 5-level mosaic."""
    fig, axes = plt.subplots(2, 2, figsize=FIGSIZE["figure1"], layout="constrained")
    ext = _extent_world()
    im = axes[0, 0].imshow(grey, cmap="gray", vmin=0, vmax=1, extent=ext)
    axes[0, 0].set_title("frame I (grey, 256 x 128 px)")
    _world_axes(axes[0, 0])
    fig.colorbar(im, ax=axes[0, 0], label="luminance")
    d = pyr.detail(level)[2]
    lim = max(np.abs(d).max(), 1e-12)
    im = axes[0, 1].imshow(d, cmap="RdBu_r", vmin=-lim, vmax=lim, extent=ext)
    rows, cols = geo.level_shape(level)
    axes[0, 1].set_title(f"diagonal details D_{level} ({cols} x {rows} cells)")
    _world_axes(axes[0, 1])
    fig.colorbar(im, ax=axes[0, 1], label="coefficient")
    rec = wavelets.reconstruct(pyr)
    im = axes[1, 0].imshow(rec, cmap="gray", vmin=0, vmax=1, extent=ext)
    err = float(np.abs(rec - grey).max())
    axes[1, 0].set_title(f"inverse transform W^-1 (max error {err:.0e})")
    _world_axes(axes[1, 0])
    fig.colorbar(im, ax=axes[1, 0], label="luminance")
    _draw_mosaic(fig, axes[1, 1], pyr)
    fig.suptitle("Haar retina: frame, details, reconstruction, decomposition")
    return _save(fig, path)


def figure2(pyr: wavelets.HaarPyramid, path: Path) -> Path:
    """H, V, D coefficients of every level k = 1..5 (rows) on the field (world metres)."""
    fig, axes = plt.subplots(geo.N_LEVELS, 3, figsize=FIGSIZE["figure2"], layout="constrained")
    ext = _extent_world()
    for k in range(1, geo.N_LEVELS + 1):
        d = pyr.detail(k)
        lim = max(np.abs(d).max(), 1e-12)
        rows, cols = geo.level_shape(k)
        for i in range(3):
            ax = axes[k - 1, i]
            im = ax.imshow(d[i], cmap="RdBu_r", vmin=-lim, vmax=lim, extent=ext)
            ax.set_title(f"level {k} ({cols} x {rows}): {DETAIL_NAMES[i]}", fontsize=9)
            ax.tick_params(labelsize=7)
            if i == 0:
                ax.set_ylabel("y (m)")
            if k == geo.N_LEVELS:
                ax.set_xlabel("x (m)")
        fig.colorbar(im, ax=axes[k - 1, :], label="coefficient", shrink=0.9)
    fig.suptitle("Haar detail coefficients of each level (1 finest .. 5 coarsest)")
    return _save(fig, path)


def _class_maps(maps: np.ndarray, path: Path, name: str, title: str, label: str, **style):
    """A 3 x 5 grid (ball, player, opponent x level) of per-cell maps (NaN drawn blank)."""
    from shared.vision import model as vm

    fig, axes = plt.subplots(3, geo.N_LEVELS, figsize=FIGSIZE[name], layout="constrained")
    ext = _extent_world()
    for row, z in enumerate(range(1, len(CLASSES))):
        for k in range(1, geo.N_LEVELS + 1):
            grid = maps[vm.level_slice(k), z].reshape(geo.level_shape(k))
            ax = axes[row, k - 1]
            im = ax.imshow(grid, extent=ext, **style)
            ax.set_facecolor("0.85")  # cells with no value (class never seen there)
            ax.set_title(f"{CLASSES[z]}, level {k}", fontsize=9)
            ax.tick_params(labelsize=7)
            if k == 1:
                ax.set_ylabel("y (m)")
            if row == 2:
                ax.set_xlabel("x (m)")
    fig.colorbar(im, ax=axes, label=label, shrink=0.8)
    fig.suptitle(title)
    return _save(fig, path)


def presence_maps(model, path: Path) -> Path:
    """log10 p(z | u): where each object can be (paddles only along their lines)."""
    return _class_maps(
        np.log10(np.maximum(model.class_prior, 1e-12)),
        path,
        "presence",
        "learned class prior p(z | u) per cell (log10; -12 = the floor: never seen there)",
        "log10 p(z | u)",
        cmap="viridis",
        vmin=-12,
        vmax=0,
    )


def bernoulli_maps(model, path: Path) -> Path:
    """The learned Bernoulli p_{z,u} = p(null | z, u), blank where z was never seen at u."""
    seen = model.counts > 0
    return _class_maps(
        np.where(seen, model.p_null, np.nan),
        path,
        "bernoulli",
        "learned Bernoulli p(null triplet | z, u) (grey: class never seen at that cell)",
        "p(null | z, u)",
        cmap="magma",
        vmin=0,
        vmax=1,
    )


def all_figures(grey: np.ndarray, pyr: wavelets.HaarPyramid, model, out: Path) -> dict[str, Path]:
    """Every figure into folder ``out``; returns name -> path."""
    out = Path(out)
    return {
        "figure1": figure1(grey, pyr, out / "figure1_frame_details_reconstruction.png"),
        "figure2": figure2(pyr, out / "figure2_levels.png"),
        "presence": presence_maps(model, out / "presence_maps.png"),
        "bernoulli": bernoulli_maps(model, out / "bernoulli_maps.png"),
    }
