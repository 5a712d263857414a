"""The container files, checked as far as they can be without a docker engine.

docker/compose.yaml is read as compose reads it (YAML with merge keys, `${VAR:-default}`
interpolation), and every command it gives a container is parsed by the real `aifpong`
argument parser and its configuration validated, so a renamed option, subcommand or
config key breaks this test instead of a deployment. The health checks are run for real:
`aifpong alive` against a real router, and so is the router docker/compose.router.yaml
runs from our image. The engine itself runs in scripts/docker-check.sh (.ci/run, after
the tests): what is checked here is that script's agreement with the files.
"""

from __future__ import annotations

import argparse
import fnmatch
import importlib.util
import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh
from conftest import Children, run_aifpong  # tests/ is on sys.path
from packaging.requirements import Requirement
from packaging.version import Version

from aifpong import cli
from services.physics.core import SCORE_TOPIC
from shared.config import load_config
from shared.messages import SCORE_KINDS, SIDES

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "compose.yaml"
ROUTER_OVERRIDE = DOCKER / "compose.router.yaml"  # the router from our image
CHECK = ROOT / "scripts" / "docker-check.sh"
ROUTER = "router"  # the compose service the others connect to, by this host name
# What compose mounts that git does not hold: the command that makes it (README documents it).
PRODUCED = {".cache": "aifpong vision train"}
# Values the compose file's header documents for its variables; {} means every default.
ENVIRONMENTS = [
    {},
    {"AIFPONG_EVIDENCE": "oracle"},
    {"AIFPONG_EVIDENCE": "fovea"},
    {"AIFPONG_PORT": "17447"},
]
_VARIABLE = re.compile(r"\$\{(\w+)(:?-)?([^}]*)\}")
_DURATION = re.compile(r"(\d+(?:\.\d+)?)(us|ms|s|m|h)")
_UNIT_S = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "m": 60.0, "h": 3600.0}


# --- reading the files -----------------------------------------------------------------


def compose() -> dict[str, Any]:
    """docker/compose.yaml as data, merge keys (`<<: *service`) resolved."""
    return yaml.safe_load(COMPOSE.read_text())


def our_containers() -> dict[str, dict[str, Any]]:
    """The services built from our Dockerfile (every one but the zenohd router)."""
    return {name: spec for name, spec in compose()["services"].items() if "build" in spec}


def interpolate(word: str, env: dict[str, str]) -> str:
    """Compose's variable substitution: ${VAR}, ${VAR:-default} (unset or empty), ${VAR-default}
    (unset only), $$ for a literal $."""

    def value(match: re.Match) -> str:
        name, operator, default = match.groups()
        got = env.get(name)
        if operator == ":-" and not got:
            return default
        if operator == "-" and got is None:
            return default
        return got or ""

    return _VARIABLE.sub(value, word.replace("$$", "\0")).replace("\0", "$")


def parse(argv: list[str]) -> argparse.Namespace:
    """``aifpong ARGV`` through the real parser, options merged as main merges them, and
    the configuration it describes validated (ConfigError fails the test)."""
    try:
        args = cli.build_parser(argv).parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"`aifpong {shlex.join(argv)}` does not parse (exit {exc.code})")
    cli._merge_global_options(args)
    args.cfg = load_config(args.config, args.overrides)
    return args


def seconds(duration: str) -> float:
    """A compose duration (1m30s, 10s, 500ms) in seconds."""
    parts = _DURATION.findall(duration)
    assert parts and "".join(n + u for n, u in parts) == duration, duration
    return sum(float(n) * _UNIT_S[u] for n, u in parts)


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of docker/Dockerfile, continuation lines joined."""
    text = re.sub(r"\\\n", " ", (DOCKER / "Dockerfile").read_text())
    found = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            found.append((word.upper(), rest.strip()))
    return found


def apt_packages(command: str) -> set[str]:
    """The packages of every `apt-get install` in a shell command line."""
    packages: set[str] = set()
    for part in re.split(r"&&|;|\|\|", command):
        words = shlex.split(part)
        if words[:2] == ["apt-get", "install"]:
            packages.update(w for w in words[2:] if not w.startswith("-"))
    return packages


def ci_packages() -> set[str]:
    """The packages .ci/run always installs when missing (its `packages=(...)` array)."""
    (array,) = re.findall(r"^packages=\(([^)]*)\)", (ROOT / ".ci" / "run").read_text(), re.M)
    return set(array.split())


def run_command(name: str, env: dict[str, str]) -> list[str]:
    return [interpolate(word, env) for word in our_containers()[name]["command"]]


# --- commands --------------------------------------------------------------------------


def test_the_compose_file_uses_only_the_variables_checked_here() -> None:
    used = {m.group(1) for m in _VARIABLE.finditer(COMPOSE.read_text())}
    assert used == {name for env in ENVIRONMENTS for name in env}


def test_every_container_is_a_known_service_and_every_service_has_one() -> None:
    assert sorted(our_containers()) == cli.known_services()


@pytest.mark.parametrize("env", ENVIRONMENTS, ids=lambda env: ",".join(env.values()) or "defaults")
@pytest.mark.parametrize("name", cli.known_services())
def test_every_command_is_a_valid_run_of_its_service(name: str, env: dict[str, str]) -> None:
    argv = run_command(name, env)
    assert "$" not in " ".join(argv), argv  # nothing left uninterpolated
    args = parse(argv)
    assert args.func is cli.cmd_run
    assert args.service == name
    assert args.connect == [f"tcp/{ROUTER}:7447"]
    if name == "proprio":  # the variable really reaches the configuration
        assert args.cfg.proprio.evidence == (env.get("AIFPONG_EVIDENCE") or "fovea")


def test_the_image_runs_the_aifpong_console_script() -> None:
    """Compose's command words are the entrypoint's arguments; the health checks call the
    script by name, so it must be what pyproject.toml installs."""
    entrypoints = [
        json.loads(rest) for word, rest in dockerfile_instructions() if word == "ENTRYPOINT"
    ]
    assert entrypoints == [["aifpong"]]
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["aifpong"] == "aifpong.cli:main"


def test_the_router_service_is_the_endpoint_and_publishes_its_port() -> None:
    router = compose()["services"][ROUTER]
    (port,) = router["ports"]
    assert interpolate(port, {}) == "7447:7447/tcp"  # the default a user gets
    assert interpolate(port, {"AIFPONG_PORT": "17447"}) == "17447:7447/tcp"
    (mount,) = router["volumes"]
    config = zenoh.Config.from_file(str(DOCKER / mount.split(":")[0]))
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]


# --- health checks ---------------------------------------------------------------------


@pytest.mark.parametrize("name", cli.known_services())
def test_every_container_checks_its_own_liveliness_token(name: str) -> None:
    spec = our_containers()[name]
    check = spec["healthcheck"]
    assert check["test"][:2] == ["CMD", "aifpong"]
    args = parse(check["test"][2:])
    assert args.command == "alive"
    assert args.services == [name]
    # The router the service itself connects to, so the token is looked for where it lives.
    assert args.connect == parse(run_command(name, {})).connect
    # One check opens a session and waits up to 1 s for the tokens: give it room.
    assert seconds(check["timeout"]) >= 5
    assert seconds(check["interval"]) >= seconds(check["timeout"])
    assert seconds(check["start_period"]) >= 30  # MuJoCo, EGL and the vision model load first
    assert int(check["retries"]) >= 1


def test_only_the_router_has_no_health_check() -> None:
    """zenohd's image holds no zenoh client to ask with; every container of ours checks."""
    without = {name for name, spec in compose()["services"].items() if "healthcheck" not in spec}
    assert without == {ROUTER}


# --- files -----------------------------------------------------------------------------


def _mounts() -> list[tuple[str, Path, str]]:
    """(service, host source resolved, container target) of every short-syntax bind mount."""
    found = []
    for name, spec in compose()["services"].items():
        for volume in spec.get("volumes", []):
            source, target, *_ = volume.split(":")
            assert source.startswith("."), f"{name}: {volume} is not a path in the repository"
            found.append((name, (DOCKER / source).resolve(), target))
    return found


def test_every_mount_exists_or_is_made_by_a_documented_command() -> None:
    assert _mounts(), "no mounts found"
    for name, source, _ in _mounts():
        relative = source.relative_to(ROOT)  # a mount outside the repository fails here
        if str(relative) in PRODUCED:
            continue  # checked below
        assert source.exists(), f"{name}: {relative} does not exist"


def test_the_cache_mount_is_where_vision_train_writes_the_model() -> None:
    """.cache is not in git: `aifpong vision train` writes the model there, at the default
    vision.model_path, and the container finds it at the same path under its WORKDIR."""
    cfg = load_config()
    (target,) = [t for _, s, t in _mounts() if s == ROOT / ".cache"]
    workdir = [rest for word, rest in dockerfile_instructions() if word == "WORKDIR"][-1]
    model = Path(cfg.vision.model_path)
    assert not model.is_absolute() and model.parts[0] == ".cache"
    assert Path(target) == Path(workdir) / ".cache"
    assert parse(PRODUCED[".cache"].split()[1:]).vision_command == "train"
    readme = (ROOT / "docs" / "usage.md").read_text()
    assert "aifpong vision train" in readme and str(model) in readme


def _dockerignored(path: str) -> bool:
    patterns = [
        line.strip()
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    return any(fnmatch.fnmatch(path, p) or fnmatch.fnmatch(path, f"**/{p}") for p in patterns)


def test_dockerfile_copies_what_the_install_needs_and_what_exists() -> None:
    sources = []
    for word, rest in dockerfile_instructions():
        if word == "COPY":
            words = [w for w in shlex.split(rest) if not w.startswith("--")]
            sources += words[:-1]
    for source in sources:
        assert (ROOT / source).exists(), source
        assert not _dockerignored(source), f"{source} is excluded by .dockerignore"
    # `pip install -e .` finds these packages (pyproject's find.include) in the context.
    find = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = {pattern.rstrip("*") for pattern in find["packages"]["find"]["include"]}
    assert packages <= set(sources)
    assert _dockerignored(".venv") and _dockerignored(".cache")  # kept out of the context


def test_dockerfile_installs_exactly_what_ci_installs() -> None:
    runs = [rest for word, rest in dockerfile_instructions() if word == "RUN"]
    image = set().union(*(apt_packages(run) for run in runs))
    assert image and image == ci_packages()


def test_the_router_image_is_the_zenoh_release_pyproject_asks_for() -> None:
    image = compose()["services"][ROUTER]["image"]
    repository, tag = image.rsplit(":", 1)
    assert repository == "eclipse/zenoh"
    version = Version(tag)  # a release number, never `latest`
    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (zenoh,) = [Requirement(d) for d in dependencies if Requirement(d).name == "eclipse-zenoh"]
    assert version in zenoh.specifier
    # The minor series pyproject starts from: protocol changes come with minor releases.
    (floor,) = [Version(s.version) for s in zenoh.specifier if s.operator in (">=", "==", "~=")]
    assert version.release[:2] == floor.release[:2]


# --- `aifpong alive`, the health check, for real ----------------------------------------


@pytest.mark.e2e
def test_alive_says_whether_a_service_holds_its_token(router: str, children: Children) -> None:
    """Exit 0 while the service runs, 1 for one that never started and after it stopped,
    2 for a name that is no service, 1 when no router answers."""
    service = children.start("run", "baseline", "--connect", router)
    up = run_aifpong("alive", "baseline", "--connect", router, "--wait", "60", timeout=90)
    assert up.returncode == 0, up.stderr
    assert service.poll() is None
    partly = run_aifpong("alive", "baseline", "physics", "--connect", router)
    assert partly.returncode == 1 and "not alive: physics" in partly.stderr
    service.terminate()
    service.wait(timeout=20)
    gone = run_aifpong("alive", "baseline", "--connect", router)
    assert gone.returncode == 1 and "not alive: baseline" in gone.stderr
    assert run_aifpong("alive", "nosuch", "--connect", router).returncode == 2
    nobody = run_aifpong("alive", "baseline", "--connect", "tcp/127.0.0.1:1")
    assert nobody.returncode == 1 and "aifpong: zenoh:" in nobody.stderr


# --- the base image and the build ------------------------------------------------------


def test_the_base_image_is_a_build_argument_defaulting_to_the_official_python() -> None:
    """`--build-arg BASE=...` (docker-check.sh gives the debootstrapped Debian); users get
    python:3.11-slim, the Python pyproject.toml requires."""
    instructions = dockerfile_instructions()
    (first_from,) = [i for i, (word, _) in enumerate(instructions) if word == "FROM"]
    assert instructions[first_from] == ("FROM", "${BASE}")
    args = [rest for word, rest in instructions[:first_from] if word == "ARG"]
    assert args == ["BASE=python:3.11-slim"]
    requires = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"]
    assert "<3.12" in requires and ">=3.11" in requires


def test_the_image_installs_into_a_venv_of_its_own() -> None:
    """The same steps on the official image and on a Debian one (PEP 668 refuses a system
    `pip install` there): a venv, first on PATH, where every pip runs."""
    instructions = dockerfile_instructions()
    runs = [rest for word, rest in instructions if word == "RUN"]
    envs = " ".join(rest for word, rest in instructions if word == "ENV")
    assert "python3 -m venv /opt/venv" in runs
    assert re.search(r"\bPATH=/opt/venv/bin:\$PATH\b", envs)
    pips = [run for run in runs if re.search(r"\bpip\b", run)]
    assert pips and all("pip install" in run for run in pips)
    assert not any("python -m" in run for run in runs)  # `python` may not exist on Debian


def test_the_ca_bundle_reaches_pip_as_a_secret_and_nothing_else() -> None:
    """The proxy's CA is mounted for the one step that downloads, never copied into a layer
    or given as a build argument (both would stay in the image and its history)."""
    instructions = dockerfile_instructions()
    (download,) = [rest for word, rest in instructions if word == "RUN" and "-r /tmp/req" in rest]
    assert download.startswith("--mount=type=secret,id=ca_bundle ")
    assert "PIP_CERT=/run/secrets/ca_bundle" in download
    later = " ".join(rest for word, rest in instructions if word in ("COPY", "ARG", "ENV"))
    assert not re.search(r"cert|\.crt|\.pem|ca_bundle", later, re.I)
    # The install of the project itself downloads nothing: no isolation, no dependencies.
    (project,) = [rest for word, rest in instructions if word == "RUN" and "-e ." in rest]
    assert "--no-build-isolation" in project and "--no-deps" in project
    assert '(--secret "id=ca_bundle,src=$ca_bundle")' in CHECK.read_text()


def test_the_dependency_layer_installs_what_pyproject_asks_for() -> None:
    out = subprocess.run(
        [sys.executable, str(DOCKER / "requirements.py")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert out == project["build-system"]["requires"] + project["project"]["dependencies"]


def test_the_base_script_makes_a_python_3_11_debian() -> None:
    text = (DOCKER / "base.sh").read_text()
    assert os.access(DOCKER / "base.sh", os.X_OK)
    subprocess.run(["bash", "-n", str(DOCKER / "base.sh")], check=True)
    assert "debootstrap --variant=minbase" in text and " bookworm " in text  # Python 3.11
    (include,) = re.findall(r'^include="([^"]+)"', text, re.M)
    assert set(include.split(",")) >= {"python3", "python3-venv"}
    assert "ENV PATH=" in text  # an imported image has no PATH for the Dockerfile to extend


# --- the router from our image -----------------------------------------------------------


def router_override() -> dict[str, Any]:
    (name,) = (spec := yaml.safe_load(ROUTER_OVERRIDE.read_text()))["services"]
    assert name == ROUTER  # the same service: the others reach it as tcp/router:7447
    return spec["services"][ROUTER]


def test_the_router_override_runs_aifpong_router_on_the_mounted_config() -> None:
    override = router_override()
    assert set(override) == {"image", "command"}  # port, mount, restart from the main file
    assert override["image"] == compose()["x-service"]["image"]
    args = parse(override["command"])
    assert args.func is cli.cmd_router
    (mount,) = compose()["services"][ROUTER]["volumes"]
    source, target, _ = mount.split(":")
    assert args.cfg.bus.router_config == target  # zenohd's --config file, read the same
    config = zenoh.Config.from_file(str(DOCKER / source))
    assert args.listen == json.loads(config.get_json("listen/endpoints"))


@pytest.mark.e2e
def test_the_router_override_serves_the_bus(children: Children) -> None:
    """Its command for real, on the host: the mounted file where it lies here and a free
    loopback port for 0.0.0.0:7447; a service connects and holds its token there."""
    from conftest import free_port

    (mount,) = compose()["services"][ROUTER]["volumes"]
    source, target, _ = mount.split(":")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    argv = [
        word.replace(target, str((DOCKER / source).resolve())).replace("tcp/0.0.0.0:7447", endpoint)
        for word in router_override()["command"]
    ]
    router = children.start(*argv)
    # A service that finds no router exits (compose restarts it): start it once it listens.
    port = int(endpoint.rsplit(":", 1)[1])
    deadline = time.monotonic() + 60
    while True:
        assert router.poll() is None, router.stderr.read().decode()
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", port)) == 0:
                break
        assert time.monotonic() < deadline, "the router never listened"
        time.sleep(0.2)
    children.start("run", "baseline", "--connect", endpoint)
    up = run_aifpong("alive", "baseline", "--connect", endpoint, "--wait", "60", timeout=90)
    assert up.returncode == 0, up.stderr
    assert router.poll() is None


# --- Debian's docker-compose 1.29 ---------------------------------------------------------


def _compose_v1() -> Any:
    spec = importlib.util.spec_from_file_location("compose_v1", DOCKER / "compose_v1.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_v1_file_drops_only_what_compose_1_29_refuses() -> None:
    module = _compose_v1()
    original = compose()
    out = subprocess.run(
        [sys.executable, str(DOCKER / "compose_v1.py"), str(COMPOSE)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "&" not in out.replace("&&", "") and "*id" not in out  # no anchors left
    v1 = yaml.safe_load(out)
    assert v1 == module.for_v1(original)
    assert set(v1) == {key for key in original if key != "name" and not key.startswith("x-")}
    assert v1["services"].keys() == original["services"].keys()
    for name, service in original["services"].items():
        expected = dict(service)
        if "healthcheck" in expected:
            expected["healthcheck"] = {
                k: v for k, v in service["healthcheck"].items() if k != "start_interval"
            }
        assert v1["services"][name] == expected, name


@pytest.mark.skipif(not shutil.which("docker-compose"), reason="Debian's docker-compose absent")
def test_docker_compose_1_29_accepts_the_v1_file_with_the_router_override(tmp_path) -> None:
    v1 = tmp_path / "compose.v1.yaml"
    v1.write_text(yaml.dump(_compose_v1().for_v1(compose())))
    for files in ([v1], [v1, ROUTER_OVERRIDE]):
        command = ["docker-compose", "-p", "aifpong-test", "--project-directory", str(DOCKER)]
        for file in files:
            command += ["-f", str(file)]
        done = subprocess.run([*command, "config"], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        router = yaml.safe_load(done.stdout)["services"][ROUTER]
        assert router["image"] == (
            "aifpong:latest" if ROUTER_OVERRIDE in files else compose()["services"][ROUTER]["image"]
        )


# --- scripts/docker-check.sh and CI ---------------------------------------------------------


def test_the_check_is_an_executable_bash_script() -> None:
    assert os.access(CHECK, os.X_OK)
    subprocess.run(["bash", "-n", str(CHECK)], check=True)
    if shutil.which("shellcheck"):
        done = subprocess.run(["shellcheck", str(CHECK)], capture_output=True, text=True)
        assert done.returncode == 0, done.stdout


def _check_array(name: str) -> list[str]:
    (array,) = re.findall(rf"^{name}=\(([^)]*)\)", CHECK.read_text(), re.M)
    return array.split()


def test_the_check_waits_for_every_service_compose_starts_with_a_health_check() -> None:
    default = {
        name
        for name, spec in compose()["services"].items()
        if "healthcheck" in spec and not spec.get("profiles")
    }
    services = _check_array("services")
    assert sorted(services) == sorted(default) and len(services) == len(default) == 5
    (victim,) = re.findall(r"^victim=(\w+)$", CHECK.read_text(), re.M)
    assert victim in services
    assert compose()["services"][victim]["restart"] in ("always", "unless-stopped", "on-failure")


def test_the_check_looks_for_the_player_hit_where_physics_publishes_it() -> None:
    text = CHECK.read_text()
    assert f"aifpong echo {SCORE_TOPIC}" in text  # the player's scoreboard
    assert '"kind") == "hit"' in text and '"side") == "player"' in text
    assert "hit" in SCORE_KINDS and "player" in SIDES


def test_ci_runs_the_check_from_nothing_after_the_tests() -> None:
    lines = [
        line.strip()
        for line in (ROOT / ".ci" / "run").read_text().splitlines()
        if line.strip() and not line.strip().startswith("#")
    ]
    (tests,) = [i for i, line in enumerate(lines) if "scripts/test.sh" in line]
    (check,) = [i for i, line in enumerate(lines) if "scripts/docker-check.sh" in line]
    assert tests < check
    assert "--fresh" in lines[check]
    assert not lines[tests].startswith("exec ")  # the check must still run after it
