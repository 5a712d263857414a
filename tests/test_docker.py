"""The container files, checked as far as they can be without a docker engine.

docker/compose.yaml is read as compose reads it (YAML with merge keys, `${VAR:-default}`
interpolation), and every command it gives a container is parsed by the real `aifpong`
argument parser and its configuration validated, so a renamed option, subcommand or
config key breaks this test instead of a deployment. The health checks are run for real:
`aifpong alive` against a real router.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import re
import shlex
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
from shared.config import load_config

ROOT = Path(__file__).resolve().parent.parent
DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "compose.yaml"
ROUTER = "router"  # the compose service the others connect to, by this host name
# What compose mounts that git does not hold: the command that makes it (README documents it).
PRODUCED = {".cache": "aifpong vision train"}
# Values the compose file's header documents for its variables; {} means every default.
ENVIRONMENTS = [{}, {"AIFPONG_EVIDENCE": "oracle"}, {"AIFPONG_EVIDENCE": "fovea"}]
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
    assert "7447:7447/tcp" in router["ports"]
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
