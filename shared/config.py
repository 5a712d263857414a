"""Configuration: TOML files in ``configs/``, validated against typed sections.

``configs/default.toml`` holds every default (with comments saying what each key does); a
user file and ``--set section.key=value`` overrides are laid over it. Every key is checked:
an unknown key, a wrong type or a value out of range is refused with a ConfigError naming
the key, before any service starts.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "default.toml"
REPO_ROOT = CONFIG_DIR.parent


def repo_path(text: str) -> Path:
    """A path from the config: absolute as given, relative ones under the repository root."""
    path = Path(text)
    return path if path.is_absolute() else REPO_ROOT / path


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names the offending key."""


def rng(lo: float | None = None, hi: float | None = None, choices: tuple | None = None) -> Any:
    """A dataclass field with its allowed range or choices in metadata."""
    return field(metadata={"lo": lo, "hi": hi, "choices": choices})


@dataclass(frozen=True)
class BusConfig:
    prefix: str = rng()
    router_listen: list = rng()
    connect: list = rng()
    mode: str = rng(choices=("client", "peer"))
    multicast_scouting: bool = rng()
    stats_period_s: float = rng(0.05, 60.0)
    router_config: str = rng()
    credentials_file: str = rng()
    user: str = rng()
    tls_root_ca: str = rng()
    tls_certificate: str = rng()
    tls_private_key: str = rng()


@dataclass(frozen=True)
class PhysicsConfig:
    timestep: float = rng(1e-4, 0.01)
    state_rate_hz: float = rng(1.0, 1000.0)
    paddle_speed: float = rng(0.01, 20.0)
    paddle_kv: float = rng(0.1, 1e5)
    player_x: float = rng(-1.5, -0.5)
    player_x_range: float = rng(0.0, 0.3)
    opponent_x: float = rng(0.5, 1.5)
    goal_x: float = rng(0.5, 1.5)
    serve_speed_min: float = rng(0.05, 20.0)
    serve_speed_max: float = rng(0.05, 20.0)
    serve_angle_max_deg: float = rng(0.0, 80.0)
    serve_toward: str = rng(choices=("player", "random", "alternate"))
    serve_delay_s: float = rng(0.0, 10.0)
    rally_timeout_s: float = rng(1.0, 600.0)
    command_timeout_s: float = rng(0.001, 10.0)
    seed: int = rng(0, 2**31 - 1)


@dataclass(frozen=True)
class OpponentConfig:
    speed: float = rng(0.01, 20.0)
    reaction_s: float = rng(0.0, 2.0)
    noise_m: float = rng(0.0, 1.0)
    gain: float = rng(0.0, 1000.0)
    rate_hz: float = rng(1.0, 1000.0)


@dataclass(frozen=True)
class CameraConfig:
    render_rate_hz: float = rng(1.0, 500.0)
    eye_rate_hz: float = rng(1.0, 2000.0)
    frame_rate_hz: float = rng(0.1, 60.0)
    eye_speed: float = rng(0.01, 1000.0)
    initial_acuity: int = rng(1, 5)
    command_timeout_s: float = rng(0.001, 10.0)


@dataclass(frozen=True)
class BaselineConfig:
    agent: str = rng(choices=("random", "tracker", "intercept"))
    rate_hz: float = rng(1.0, 1000.0)
    tracker_gain: float = rng(0.0, 1000.0)
    intercept_gain: float = rng(0.0, 1000.0)
    random_hold_s: float = rng(0.01, 10.0)
    seed: int = rng(0, 2**31 - 1)


@dataclass(frozen=True)
class ProprioConfig:
    rate_hz: float = rng(1.0, 1000.0)
    evidence: str = rng(choices=("oracle", "fovea"))
    oracle_noise_m: float = rng(0.0, 1.0)
    oracle_rate_hz: float = rng(0.0, 1000.0)
    oracle_dropout: float = rng(0.0, 0.99)
    oracle_seed: int = rng(0, 2**31 - 1)
    ball_sd_m: float = rng(1e-5, 1.0)
    paddle_sd_m: float = rng(1e-5, 1.0)
    embedding_order: int = rng(1, 6)
    cause_order: int = rng(1, 4)
    smoothness_s: float = rng(1e-4, 1.0)
    state_precision: list = rng()
    target_precision: float = rng(1e-6, 1e12)
    action_precision: float = rng(0.0, 1e6)
    action_time_s: float = rng(1e-4, 10.0)
    paddle_relaxation: float = rng(0.1, 1e4)
    target_gain: float = rng(0.1, 1e4)
    ball_q: float = rng(0.0, 1e6)
    surprise_gate: float = rng(0.1, 1e6)
    surprise_speed_sd: float = rng(0.0, 100.0)
    hit_speed_sd: float = rng(0.0, 100.0)
    corner_speed_sd: float = rng(0.0, 100.0)
    opponent_q: float = rng(1e-6, 1e4)
    negative_findings: bool = rng()
    prediction_horizons_s: list = rng()
    intero_timeout_s: float = rng(0.0, 10.0)
    fuse_prediction: bool = rng()


@dataclass(frozen=True)
class SensoryConfig:
    rate_hz: float = rng(1.0, 2000.0)
    mdp_rate_hz: float = rng(0.5, 200.0)
    ball_preference: float = rng(0.0, 50.0)
    selection: str = rng(choices=("argmax", "sample"))
    alpha: float = rng(0.0, 1e6)
    seed: int = rng(0, 2**31 - 1)
    prediction_timeout_s: float = rng(0.0, 10.0)
    diffusion_stay: float = rng(0.0, 1.0)
    prior_floor: float = rng(0.0, 0.5)
    eye_kappa: float = rng(0.1, 1e5)
    landing_aware: bool = rng()
    place_information: bool = rng()


@dataclass(frozen=True)
class InteroConfig:
    rate_hz: float = rng(0.5, 200.0)
    x_bins: int = rng(2, 64)
    y_bins: int = rng(2, 64)
    headings: int = rng(4, 64)
    paddle_bins: int = rng(2, 64)
    horizon: int = rng(1, 64)
    gamma: float = rng(0.0, 1e4)
    persistence: float = rng(0.0, 0.999)
    hit_nats: float = rng(0.0, 50.0)
    miss_nats: float = rng(0.0, 50.0)
    prior_counts: float = rng(1e-3, 1e6)
    naive: bool = rng()
    learn: bool = rng()
    learning_rate: float = rng(0.0, 100.0)
    novelty: bool = rng()
    rule_samples: int = rng(1, 10_000)
    seed: int = rng(0, 2**31 - 1)
    load_counts: str = rng()
    save_counts: str = rng()
    checkpoint_s: float = rng(0.0, 1e6)
    checkpoint_dir: str = rng()


@dataclass(frozen=True)
class UpConfig:
    services: list = rng()
    restart_backoff_s: float = rng(0.05, 60.0)
    restart_backoff_max_s: float = rng(0.05, 600.0)
    start_timeout_s: float = rng(1.0, 600.0)
    monitor_rate_hz: float = rng(0.2, 30.0)


@dataclass(frozen=True)
class VisionConfig:
    model_path: str = rng()
    train_frames: int = rng(10, 10_000_000)
    train_seed: int = rng(0, 2**31 - 1)
    test_frames: int = rng(1, 1_000_000)
    test_seed: int = rng(0, 2**31 - 1)
    render_every: int = rng(1, 1000)
    segment_frames: int = rng(1, 1_000_000)
    random_pose_fraction: float = rng(0.0, 1.0)
    null_eps: float = rng(0.0, 0.01)
    label_min_fraction: float = rng(0.0, 1.0)
    null_strength: float = rng(0.0, 1e6)
    mean_strength: float = rng(1e-6, 1e6)
    cov_strength: float = rng(4.001, 1e6)
    class_floor: float = rng(1e-300, 1e-2)
    class_smoothing: float = rng(0.0, 1e6)


@dataclass(frozen=True)
class Config:
    bus: BusConfig
    physics: PhysicsConfig
    opponent: OpponentConfig
    camera: CameraConfig
    baseline: BaselineConfig
    up: UpConfig
    vision: VisionConfig
    proprio: ProprioConfig
    sensory: SensoryConfig
    intero: InteroConfig

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_SECTIONS: dict[str, type] = {f.name: f.type for f in dataclasses.fields(Config)}
_SECTION_TYPES = get_type_hints(Config)


def _merge(base: dict, over: dict, where: str = "") -> dict:
    out = dict(base)
    for key, value in over.items():
        path = f"{where}{key}"
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value, path + ".")
        else:
            out[key] = value
    return out


def _check_value(key: str, hint: type, meta: dict, value: Any) -> Any:
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if hint is bool and not isinstance(value, bool):
        raise ConfigError(f"config key '{key}' must be true or false, got {value!r}")
    if hint is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ConfigError(f"config key '{key}' must be an integer, got {value!r}")
    if not isinstance(value, hint):
        raise ConfigError(
            f"config key '{key}' must be {hint.__name__}, got {type(value).__name__} {value!r}"
        )
    if hint is float and value != value:
        raise ConfigError(f"config key '{key}' is NaN")
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    if lo is not None and value < lo:
        raise ConfigError(f"config key '{key}' = {value!r} is below its minimum {lo}")
    if hi is not None and value > hi:
        raise ConfigError(f"config key '{key}' = {value!r} is above its maximum {hi}")
    if choices is not None and value not in choices:
        raise ConfigError(f"config key '{key}' = {value!r} is not one of {list(choices)}")
    return value


def _build_section(name: str, cls: type, raw: Any) -> Any:
    if not isinstance(raw, dict):
        raise ConfigError(f"config section '{name}' must be a table")
    hints = get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    for key in raw:
        if key not in known:
            raise ConfigError(f"config key '{name}.{key}' is unknown (known: {', '.join(known)})")
    values = {}
    for key, f in known.items():
        if key not in raw:
            raise ConfigError(f"config key '{name}.{key}' is missing")
        values[key] = _check_value(f"{name}.{key}", hints[key], dict(f.metadata), raw[key])
    return cls(**values)


def _check_consistency(cfg: Config) -> None:
    p = cfg.physics
    if p.serve_speed_min > p.serve_speed_max:
        raise ConfigError("config key 'physics.serve_speed_min' exceeds physics.serve_speed_max")
    if p.goal_x <= abs(p.player_x) or p.goal_x <= p.opponent_x:
        raise ConfigError("config key 'physics.goal_x' must lie behind both paddles")
    if p.state_rate_hz * p.timestep > 1.0:
        raise ConfigError("config key 'physics.state_rate_hz' exceeds the physics step rate")
    if not cfg.bus.prefix or "*" in cfg.bus.prefix or cfg.bus.prefix.endswith("/"):
        raise ConfigError("config key 'bus.prefix' must be a non-empty key without '*' or '/'")
    if ":" in cfg.bus.user:  # credentials files split each line at its first ':'
        raise ConfigError("config key 'bus.user' must not contain ':'")
    _check_proprio(cfg.proprio)
    _check_intero(cfg.intero)


def _positive_numbers(key: str, values: list, length: int | None, hi: float) -> None:
    """Each item a finite number in (0, hi]; exactly ``length`` of them when given."""
    if length is not None and len(values) != length:
        raise ConfigError(f"config key '{key}' needs {length} numbers, got {len(values)}")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 < v <= hi:
            raise ConfigError(f"config key '{key}': {v!r} is not a number in (0, {hi}]")


def _check_proprio(p: ProprioConfig) -> None:
    _positive_numbers("proprio.state_precision", p.state_precision, 8, 1e12)
    _positive_numbers("proprio.prediction_horizons_s", p.prediction_horizons_s, None, 10.0)
    if len(p.prediction_horizons_s) > 16:
        raise ConfigError("config key 'proprio.prediction_horizons_s' holds more than 16 times")
    if p.oracle_rate_hz > p.rate_hz:
        raise ConfigError("config key 'proprio.oracle_rate_hz' exceeds proprio.rate_hz")


def _check_intero(i: InteroConfig) -> None:
    if i.naive and i.load_counts:
        raise ConfigError(
            "config keys 'intero.naive' and 'intero.load_counts' both set: naive starts from "
            "flat counts, load_counts from a file; choose one"
        )


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``section.key=value`` (value in TOML syntax, bare words taken as strings)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    path, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return path.strip().split("."), value


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Defaults, then the file at ``path``, then ``section.key=value`` overrides; validated."""
    raw = _read_toml(DEFAULT_CONFIG)
    if path is not None:
        raw = _merge(raw, _read_toml(Path(path)))
    for text in overrides or []:
        keys, value = parse_override(text)
        patch: dict = {}
        node = patch
        for key in keys[:-1]:
            node = node.setdefault(key, {})
        node[keys[-1]] = value
        raw = _merge(raw, patch)
    for name in raw:
        if name not in _SECTIONS:
            raise ConfigError(f"config section '{name}' is unknown (known: {', '.join(_SECTIONS)})")
    sections = {}
    for name in _SECTIONS:
        if name not in raw:
            raise ConfigError(f"config section '{name}' is missing")
        sections[name] = _build_section(name, _SECTION_TYPES[name], raw[name])
    cfg = Config(**sections)
    _check_consistency(cfg)
    return cfg


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
