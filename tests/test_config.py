"""Config loading: defaults, overlays, overrides, and errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.config import DEFAULT_CONFIG, ConfigError, load_config


def test_defaults_load_and_every_section_is_present() -> None:
    cfg = load_config()
    assert cfg.bus.prefix == "aifpong"
    assert cfg.physics.timestep == pytest.approx(0.002)
    assert set(cfg.to_dict()) == {
        "bus",
        "physics",
        "opponent",
        "camera",
        "baseline",
        "up",
        "vision",
        "proprio",
        "sensory",
        "intero",
    }


def test_user_file_and_overrides_layer_in_order(tmp_path: Path) -> None:
    user = tmp_path / "user.toml"
    user.write_text('[physics]\npaddle_speed = 0.5\n[bus]\nprefix = "match2"\n')
    cfg = load_config(user, overrides=["physics.paddle_speed=0.7", "baseline.agent=random"])
    assert cfg.physics.paddle_speed == pytest.approx(0.7)
    assert cfg.bus.prefix == "match2"
    assert cfg.baseline.agent == "random"
    assert cfg.physics.timestep == pytest.approx(0.002)  # untouched defaults stay


@pytest.mark.parametrize(
    ("override", "key", "words"),
    [
        ("physics.paddle_sped=1.0", "physics.paddle_sped", "unknown"),
        ("physics.paddle_speed='fast'", "physics.paddle_speed", "must be float"),
        ("physics.paddle_speed=-1.0", "physics.paddle_speed", "below its minimum"),
        ("camera.initial_acuity=9", "camera.initial_acuity", "above its maximum"),
        ("camera.initial_acuity=1.5", "camera.initial_acuity", "integer"),
        ("baseline.agent=genius", "baseline.agent", "not one of"),
        ("bus.multicast_scouting=1", "bus.multicast_scouting", "true or false"),
        ("nosuch.key=1", "nosuch", "unknown"),
        ("physics.serve_speed_min=5.0", "physics.serve_speed_min", "exceeds"),
        ("proprio.evidence='telepathy'", "proprio.evidence", "not one of"),
        ("proprio.state_precision=[1.0, 2.0]", "proprio.state_precision", "needs 8"),
        ("proprio.state_precision=[1,1,1,1,1,1,1,-1]", "proprio.state_precision", "not a number"),
        ("proprio.prediction_horizons_s=['soon']", "proprio.prediction_horizons_s", "not a number"),
        ("proprio.oracle_rate_hz=500.0", "proprio.oracle_rate_hz", "exceeds"),
        ("proprio.oracle_dropout=1.0", "proprio.oracle_dropout", "above its maximum"),
    ],
)
def test_bad_values_are_refused_naming_the_key(override: str, key: str, words: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[override])
    assert key in str(info.value) and words in str(info.value)


def test_naive_level_four_cannot_also_load_counts() -> None:
    with pytest.raises(ConfigError, match="both set: naive starts from flat counts"):
        load_config(overrides=["intero.naive=true", "intero.load_counts='counts.npz'"])


def test_bad_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[physics\npaddle_speed = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(broken)
    flat = tmp_path / "flat.toml"
    flat.write_text("physics = 3\n")
    with pytest.raises(ConfigError, match="'physics' must be a table"):
        load_config(flat)


def test_default_file_documents_every_key() -> None:
    # Every key line in default.toml carries a comment saying what it does (or the line
    # above does, for grouped keys).
    lines = DEFAULT_CONFIG.read_text().splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.lstrip().startswith("#"):
            has_comment = "#" in line or lines[i - 1].strip().startswith("#")
            grouped = i > 0 and "=" in lines[i - 1]
            assert has_comment or grouped, f"undocumented config line: {line!r}"
