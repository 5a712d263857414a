"""The vision composition root on the real pipeline: a small model's held-out accuracy, the
`aifpong vision` subcommands, the figures and the default model's cache."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from conftest import run_aifpong  # tests/ is on sys.path (rootdir conftest)
from scipy.stats import chi2

from aifpong import vision
from shared.config import load_config
from shared.vision import figures
from shared.vision import model as vm

ROOT = Path(__file__).resolve().parent.parent
# Ball vs not-ball balanced accuracy floors of a 300-frame model on 40 held-out frames, for
# samples at acuity h against the label of their level-h cell. The default model (10000
# frames) reaches 0.9985 / 0.998 / 0.993 / 0.986 / 0.986 on 1000 held-out frames; a
# 300-frame one about 0.9996 / 1.0 / 0.994 / 0.986 / 0.968, so these floors leave margin
# for another machine's renderer or a changed default.
ACUITY_FLOORS = {1: 0.95, 2: 0.93, 3: 0.92, 4: 0.9, 5: 0.9}
# The same for each level's weak model alone (one triplet): level 1 is capped near 0.85 by a
# Haar fact, a 2 x 2 block inside the 4 x 4 px ball is uniform, so its triplet is null like
# the background's (the default model: 0.85 / 0.998 / 0.992 / 0.979 / 0.986; 300 frames:
# 0.81 / 0.99 / 0.98 / 0.96 / 0.97).
LEVEL_FLOORS = {1: 0.75, 2: 0.93, 3: 0.92, 4: 0.88, 5: 0.88}


@pytest.fixture(scope="module")
def small_model(small_vision_model) -> tuple[vm.WeakModels, dict]:
    return small_vision_model


def test_small_model_tells_the_ball_from_the_rest_on_held_out_frames(small_model) -> None:
    model, summary = small_model
    assert summary["seed"] != model.meta["train_seed"]
    for h, floor in ACUITY_FLOORS.items():
        value = summary["acuity"][str(h)]["ball_balanced_accuracy"]
        assert value is not None and value >= floor, (h, value)
    for k, floor in LEVEL_FLOORS.items():
        value = summary["levels"][str(k)]["ball_balanced_accuracy"]
        assert value is not None and value >= floor, (k, value)
    # Background is always recognised: a null triplet is what it always shows.
    for k in range(1, 6):
        assert summary["levels"][str(k)]["recall"]["background"] > 0.99
    assert model.confusion["level"].shape == (5, 4, 4)
    assert model.confusion["acuity"].shape == (5, 5, 4, 4)


def test_training_statistics_obey_the_rules(small_model) -> None:
    model, _ = small_model
    # The table is flat grey: background cells never showed a non-null triplet.
    bg = model.counts[:, 0] > 0
    assert np.all(model.null_counts[bg, 0] == model.counts[bg, 0])
    assert np.all(model.p_null[bg, 0] == 1.0)
    # No paddle ever appears at the other end of the table.
    far = vm.flat_index(np.array([1, 30, 120]))  # x ~ +1.3 m: the opponent's line, not the player's
    near = vm.flat_index(np.array([1, 30, 7]))  # x ~ -1.3 m
    assert model.class_prior[far, 2] < 1e-11 and model.class_prior[near, 3] < 1e-11


def _png_size(path: Path) -> tuple[int, int]:
    header = path.read_bytes()[:24]
    assert header[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", header[16:24])


def test_vision_subcommands_end_to_end(tmp_path: Path) -> None:
    model_file = tmp_path / "m.npz"
    sets = ["--set", "vision.segment_frames=30"]
    train = run_aifpong(
        *sets, "vision", "train", "--frames", "30", "--seed", "3", "--test-frames", "4",
        "--out", str(model_file), "--json", "--no-progress",
    )  # fmt: skip
    assert train.returncode == 0, train.stderr
    summary = json.loads(train.stdout)
    cfg = load_config(overrides=["vision.segment_frames=30"])
    assert summary["frames"] == 30 and summary["seed"] == 3
    assert summary["config_hash"] == vision.config_hash(cfg, 30, 3)
    meta = vm.read_meta(model_file)
    assert meta["format_version"] == vm.FORMAT_VERSION and meta["frames"] == 30
    assert meta["confusion_frames"] == 4

    tm = run_aifpong(
        *sets, "vision", "test-models", "--model", str(model_file), "--frames", "3", "--json"
    )
    assert tm.returncode == 0, tm.stderr
    models = json.loads(tm.stdout)
    for k in range(1, 6):
        conf = np.array(models["levels"][str(k)]["confusion"])
        assert conf.shape == (4, 4) and conf.sum() == 3 * (8192 >> (2 * (k - 1)))
        assert set(models["acuity"][str(k)]["ball_balanced_accuracy_vs_level"]) == {
            str(j) for j in range(k, 6)
        }
    assert vm.WeakModels.load(model_file).confusion["level"].sum() == 3 * vm.N_CELLS

    tg = run_aifpong(
        *sets, "vision", "test-gaussians", "--model", str(model_file), "--frames", "2", "--json"
    )
    assert tg.returncode == 0, tg.stderr
    gauss = json.loads(tg.stdout)
    assert gauss["chi2_3"]["0.9"] == pytest.approx(chi2.ppf(0.9, 3))
    for row in gauss["levels"].values():
        inside = [row["inside"][q] for q in ("0.5", "0.9", "0.99")]
        assert inside == sorted(inside) and inside[0] >= 0.0 and inside[-1] <= 1.0

    out = tmp_path / "figs"
    fig = run_aifpong(*sets, "vision", "figures", "--model", str(model_file), "--out", str(out))
    assert fig.returncode == 0, fig.stderr
    for name in figures.FIGSIZE:
        (path,) = out.glob(f"{name}*.png")
        assert path.stat().st_size > 20_000, name  # drawn, not blank
        assert _png_size(path) == figures.image_size(name), name


def test_default_model_is_trained_once_and_retrained_on_a_new_config(tmp_path: Path) -> None:
    path = tmp_path / "cache" / "model.npz"
    tiny = [
        f"vision.model_path='{path}'",
        "vision.train_frames=20",
        "vision.test_frames=2",
        "vision.segment_frames=20",
    ]
    cfg = load_config(overrides=tiny)
    model = vision.ensure_default_model(cfg, progress=False)
    assert path.exists() and model.meta["config_hash"] == vision.config_hash(cfg)
    assert model.confusion["level"].sum() == 2 * vm.N_CELLS
    stamp = path.stat().st_mtime_ns
    again = vision.ensure_default_model(cfg, progress=False)
    assert path.stat().st_mtime_ns == stamp  # loaded from the cache, not retrained
    np.testing.assert_array_equal(again.p_null, model.p_null)
    # A game under another seed (aifpong sim --seed) shapes no model: still the cache.
    reseeded = load_config(overrides=[*tiny, "physics.seed=5"])
    vision.ensure_default_model(reseeded, progress=False)
    assert path.stat().st_mtime_ns == stamp
    other = load_config(overrides=[*tiny, "vision.train_seed=9"])
    retrained = vision.ensure_default_model(other, progress=False)
    assert retrained.meta["config_hash"] == vision.config_hash(other) != vision.config_hash(cfg)
    assert vm.read_meta(path)["train_seed"] == 9
