"""Static checks of the repository: ruff lint and format, and the deployment files.

Docker has no engine on the development machines, so the image and the compose file are
checked for what can be checked without one: the zenohd config loads in zenoh and says
what our in-process router says, the compose file parses and wires every service to the
router, the Dockerfile installs what CI installs and copies only what exists.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import zenoh

from shared.bus import zenoh_config
from shared.config import Config, load_config

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"
ROUTER_JSON5 = ROOT / "configs" / "zenoh" / "router.json5"
NODE_SERVICES = ("physics", "camera", "proprio", "sensory", "intero", "baseline")
# Services that command the player's paddle: only one of them may start by default.
PLAYERS = ("proprio", "baseline")


def _ruff(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ruff", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_ruff_check_passes() -> None:
    result = _ruff("check", ".")
    assert result.returncode == 0, result.stdout + result.stderr


def test_ruff_format_check_passes() -> None:
    result = _ruff("format", "--check", ".")
    assert result.returncode == 0, result.stdout + result.stderr


# --- zenohd config ---------------------------------------------------------------------


def _json(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


def test_zenohd_config_matches_in_process_router(cfg: Config) -> None:
    theirs = zenoh.Config.from_file(str(ROUTER_JSON5))
    ours = zenoh_config(cfg.bus, mode="router")
    for key in ("mode", "scouting/multicast/enabled", "timestamping/enabled"):
        assert _json(theirs, key) == _json(ours, key), key
    # Same port; the container listens on every interface instead of loopback only.
    (endpoint,) = _json(theirs, "listen/endpoints")
    assert endpoint == "tcp/0.0.0.0:7447"
    ports = {ep.rsplit(":", 1)[-1] for ep in _json(ours, "listen/endpoints")}
    assert ports == {"7447"}


# --- compose ---------------------------------------------------------------------------


def _compose() -> dict:
    """The compose file as data; without PyYAML a line-based reading of its simple form."""
    text = (DOCKER / "compose.yaml").read_text()
    try:
        import yaml
    except ImportError:
        return _compose_by_lines(text)
    data = yaml.safe_load(text)
    for service in data["services"].values():  # drop what merge keys brought in
        service.setdefault("environment", {})
    return data


def _compose_by_lines(text: str) -> dict:
    """Services, their image and command from the two-space-indented layout we write."""
    services: dict[str, dict] = {}
    current = None
    in_services = False
    for line in text.splitlines():
        if line.startswith("services:"):
            in_services = True
        elif in_services and re.match(r"^  [a-z]+:\s*$", line):
            current = services.setdefault(line.strip()[:-1], {"environment": {}})
        elif in_services and current is not None and (m := re.match(r"^    (\w+): (.+)$", line)):
            key, value = m.groups()
            current[key] = json.loads(value) if value.startswith("[") else value
    anchor = re.search(r"MUJOCO_GL: (\w+)", text)
    for name, service in services.items():
        if name != "router" and anchor:
            service["environment"]["MUJOCO_GL"] = anchor.group(1)
    return {"services": services}


def test_compose_wires_every_service_to_the_router() -> None:
    from aifpong.cli import known_services

    services = _compose()["services"]
    assert sorted(NODE_SERVICES) == known_services()  # a new service needs its container
    assert set(services) == {"router", *NODE_SERVICES}
    router = services["router"]
    assert router["image"].startswith("eclipse/zenoh")
    assert router["command"][:2] == ["--config", "/etc/zenoh/router.json5"]
    for name in NODE_SERVICES:
        command = services[name]["command"]
        assert command[-4:] == ["run", name, "--connect", "tcp/router:7447"], name
        assert services[name]["environment"].get("MUJOCO_GL") == "egl", name
    # proprio's evidence comes from AIFPONG_EVIDENCE (fovea unless asked): a valid override.
    assert services["proprio"]["command"][:2] == [
        "--set",
        "proprio.evidence='${AIFPONG_EVIDENCE:-fovea}'",
    ]
    assert all(len(services[n]["command"]) == 4 for n in NODE_SERVICES if n != "proprio")
    for value in ("oracle", "fovea"):
        cfg = load_config(overrides=[f"proprio.evidence='{value}'"])
        assert cfg.proprio.evidence == value


def test_compose_starts_one_player_and_the_whole_hierarchy_by_default() -> None:
    services = _compose()["services"]
    default = [name for name in PLAYERS if not services[name].get("profiles")]
    assert default == ["proprio"]
    started = {name for name, spec in services.items() if not spec.get("profiles")}
    assert {"physics", "camera", "sensory", "proprio", "intero"} <= started


def test_compose_mounts_the_router_config_that_exists() -> None:
    text = (DOCKER / "compose.yaml").read_text()
    (mount,) = re.findall(r"-\s*(\S+router\.json5):/etc/zenoh/router\.json5", text)
    assert (DOCKER / mount).resolve() == ROUTER_JSON5


def test_zenoh_image_tag_follows_the_python_binding() -> None:
    """zenohd and eclipse-zenoh must speak the same protocol: pin the same release."""
    text = (DOCKER / "compose.yaml").read_text()
    (tag,) = re.findall(r"image:\s*eclipse/zenoh:(\S+)", text)
    import importlib.metadata

    binding = importlib.metadata.version("eclipse-zenoh")
    assert tag.split(".")[:2] == binding.split(".")[:2]


# --- Dockerfile and CI -----------------------------------------------------------------


def _debian_packages(text: str) -> set[str]:
    return set(re.findall(r"\blib[a-z0-9-]+\d\b|\blibgl1-mesa-dri\b", text))


def test_dockerfile_installs_what_ci_installs_and_runs_aifpong() -> None:
    dockerfile = (DOCKER / "Dockerfile").read_text()
    # The base is a build argument: python:3.11-slim by default, a debootstrapped Debian
    # where no registry image can be pulled (scripts/docker-check.sh).
    assert re.search(r"^ARG BASE=python:3\.11-slim$", dockerfile, re.M)
    assert re.search(r"^FROM \$\{BASE\}$", dockerfile, re.M)
    ci = (ROOT / ".ci" / "run").read_text()
    ci_packages = _debian_packages(ci.split("packages=(", 1)[1].split(")", 1)[0])
    assert ci_packages, "no package list found in .ci/run"
    assert _debian_packages(dockerfile) >= ci_packages
    assert 'ENTRYPOINT ["aifpong"]' in dockerfile
    assert re.search(r"^\s*MUJOCO_GL=egl\b", dockerfile, re.M)  # in the ENV block


def test_dockerfile_copies_only_what_exists() -> None:
    dockerfile = (DOCKER / "Dockerfile").read_text()
    sources = [
        word
        for line in re.findall(r"^COPY (.+)$", dockerfile, re.M)
        for word in line.split()[:-1]  # every word but the destination
    ]
    # The packages, and configs/ beside them: the config loader finds default.toml relative
    # to shared/, which only an editable install keeps (a wheel carries no configs/).
    assert {"pyproject.toml", "aifpong", "shared", "services", "configs"} <= set(sources)
    # pip reads the readme named in pyproject.toml while installing: it must be copied too.
    readme = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["readme"]
    assert readme in sources
    assert re.search(r"^RUN pip install .*-e \.$", dockerfile, re.M)
    for source in sources:
        assert (ROOT / source).exists(), source


@pytest.mark.parametrize("script", ["scripts/up.sh", "scripts/test.sh", ".ci/run"])
def test_shell_scripts_parse_and_are_executable(script: str) -> None:
    path = ROOT / script
    assert path.stat().st_mode & 0o111, f"{script} is not executable"
    assert path.read_text().startswith("#!/usr/bin/env bash\n")
    assert "set -euo pipefail" in path.read_text()
    result = subprocess.run(["bash", "-n", str(path)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
