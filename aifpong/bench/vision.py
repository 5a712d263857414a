"""Benchmarks of the weak generative models (wired into `aifpong bench` by its owner).

- ``recognition_us``: one foveal sample at full acuity (5 triplets, 15 coefficients), all 4
  classes: q(z | v, u) and ln L(z) by WeakModels.recognise (target < 50 us);
- ``recognition_frame_ms``: ln p(v | z, u) of every cell of one frame (10912 x 4);
- ``vision_fit_s``: fitting the models from accumulated statistics (shrinkage included).

The models come from a small training run (recognition costs the same whatever the
training size), so the benchmark never depends on a cached model file.
"""

from __future__ import annotations

import time

import numpy as np

from shared.config import Config


def bench_vision(cfg: Config, quick: bool) -> dict:
    """Recognition and fitting times of the weak models (see the module doc)."""
    from aifpong import vision
    from shared.vision import model as vm
    from shared.vision import wavelets

    n_frames = 20 if quick else 100
    stats = vm.Stats(eps=cfg.vision.null_eps)
    kept = []
    for frame in vision.frames(cfg, n_frames, seed=12345):
        stats.add_frame(frame.triplets, frame.labels)
        kept.append(frame)
    start = time.perf_counter()
    model = vm.fit(stats, vision.shrinkage(cfg))
    fit_s = time.perf_counter() - start
    rng = np.random.default_rng(0)
    samples = []
    for i in range(64):
        frame = kept[i % len(kept)]
        nx, ny = rng.uniform(-1, 1, 2)
        samples.append(wavelets.foveal_sample(frame.pyramid, nx, ny, 1))
    repeats = 2000 if quick else 20000
    for cells, coeffs in samples:  # warm caches
        model.recognise(cells, coeffs)
    start = time.perf_counter()
    for i in range(repeats):
        cells, coeffs = samples[i & 63]
        model.recognise(cells, coeffs)
    recognition_us = 1e6 * (time.perf_counter() - start) / repeats
    cells_all = np.arange(vm.N_CELLS)
    frame_repeats = 5 if quick else 20
    start = time.perf_counter()
    for i in range(frame_repeats):
        model.loglik_cells(cells_all, kept[i % len(kept)].triplets)
    frame_ms = 1e3 * (time.perf_counter() - start) / frame_repeats
    return {
        "recognition_us": recognition_us,
        "recognition_frame_ms": frame_ms,
        "vision_fit_s": fit_s,
    }
