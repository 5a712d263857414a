"""Security over real Zenoh sessions: user/password authentication, access control, TLS.

A router in this process starts from configs/zenoh/router-secure.json5 with a credentials
file written here; clients sign in through shared.bus as the services would. Then
`aifpong up --secure` plays a short match with per-run credentials.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import select
import shutil
import stat
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest
import zenoh
from conftest import Children, free_port, make_state, run_aifpong  # tests/ is on sys.path

from shared.bus import (
    AGENT_SERVICES,
    TRUE_STATE_TOPICS,
    Bus,
    BusError,
    Tap,
    connected_bus,
    open_router,
    open_session,
)
from shared.config import CONFIG_DIR, BusConfig, Config, ConfigError, load_config
from shared.credentials import PASSWORD_ENV, new_passwords, write_credentials
from shared.messages import PhysicsState, decode
from shared.service import Subscription

SECURE_JSON5 = CONFIG_DIR / "zenoh" / "router-secure.json5"
IDENTITIES = ("physics", "camera", "sensory", "proprio", "intero", "baseline", "monitor")
PADDLE, EYE = "physics/cmd/paddle", "camera/cmd/eye"
SETTLE_S = 0.3  # for subscriber declarations to reach the router and the publishers


@pytest.fixture(autouse=True)
def no_password_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """A password in the environment would win over every credentials file used here."""
    monkeypatch.delenv(PASSWORD_ENV, raising=False)


@dataclasses.dataclass
class SecureRouter:
    """A secured router of this process: where it listens, who may sign in."""

    endpoint: str
    credentials: Path  # every identity's line
    session: zenoh.Session  # the router's own: access control applies to remote sessions only


@contextlib.contextmanager
def secure_router(
    cfg: Config, tmp: Path, scheme: str = "tcp", **tls: str
) -> Iterator[SecureRouter]:
    """The secured router on a free loopback port, every identity in its credentials."""
    credentials = write_credentials(tmp / "credentials", new_passwords(IDENTITIES))
    bus_cfg = dataclasses.replace(
        cfg.bus, router_config=str(SECURE_JSON5), credentials_file=str(credentials), **tls
    )
    endpoint = f"{scheme}/127.0.0.1:{free_port()}"
    session = open_router(bus_cfg, listen=[endpoint])
    try:
        yield SecureRouter(endpoint, credentials, session)
    finally:
        session.close()


def signed_in(
    stack: contextlib.ExitStack, cfg: Config, router: SecureRouter, user: str, **tls: str
) -> Bus:
    """A Bus of ``user`` on the router (its password from the credentials file)."""
    bus_cfg = dataclasses.replace(
        cfg.bus, user=user, credentials_file=str(router.credentials), **tls
    )
    return stack.enter_context(connected_bus(bus_cfg, user, connect=[router.endpoint]))


def refused(bus_cfg: BusConfig, endpoint: str) -> bool:
    """Whether the router turns a session with these settings away at its opening."""
    try:
        open_session(bus_cfg, connect=[endpoint]).close()
    except BusError as exc:
        return "Unable to connect" in str(exc)
    return False


def senders(tap: Tap) -> set[str]:
    """Who put the raw payloads a tap heard (each sender puts its own name)."""
    return {payload.decode() for _, payload, _, _ in tap.drain()}


# --- authentication --------------------------------------------------------------------


def test_wrong_password_unknown_user_and_no_user_cannot_open_a_session(
    cfg: Config, tmp_path: Path
) -> None:
    with secure_router(cfg, tmp_path) as router:
        wrong = write_credentials(tmp_path / "wrong", {"physics": "not-the-password"})
        stranger = write_credentials(tmp_path / "stranger", {"intruder": "anything"})
        attempts = {
            "wrong password": dataclasses.replace(
                cfg.bus, user="physics", credentials_file=str(wrong)
            ),
            "unknown user": dataclasses.replace(
                cfg.bus, user="intruder", credentials_file=str(stranger)
            ),
            "no user": cfg.bus,
        }
        # zenoh refuses the link during its handshake: the session never opens, so there
        # is nothing it could put or get.
        outcome = {what: refused(bus_cfg, router.endpoint) for what, bus_cfg in attempts.items()}
        assert outcome == dict.fromkeys(attempts, True)
        # The right password opens (so the refusals above were about the credentials).
        right = dataclasses.replace(
            cfg.bus, user="physics", credentials_file=str(router.credentials)
        )
        assert not refused(right, router.endpoint)


def test_missing_or_bad_credentials_are_refused_naming_the_key(cfg: Config, tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    bad.write_text("physics:pw\nno colon here\n")
    cases = {
        "cannot read": dataclasses.replace(
            cfg.bus, user="x", credentials_file=str(tmp_path / "nope")
        ),
        "line 2 is not": dataclasses.replace(cfg.bus, user="physics", credentials_file=str(bad)),
        "no password: set AIFPONG_BUS_PASSWORD": dataclasses.replace(cfg.bus, user="physics"),
    }
    for words, bus_cfg in cases.items():
        with pytest.raises(ConfigError, match=words):
            open_session(bus_cfg, connect=["tcp/127.0.0.1:9"])
    with pytest.raises(ConfigError, match=r"'bus\.credentials_file'.*line 2"):
        open_router(dataclasses.replace(cfg.bus, credentials_file=str(bad)))
    with pytest.raises(ConfigError, match=r"needs config keys 'bus\.tls_certificate'"):
        open_router(cfg.bus, listen=[f"tls/127.0.0.1:{free_port()}"])
    with pytest.raises(ConfigError, match=r"'bus\.user' must not contain ':'"):
        load_config(overrides=["bus.user='a:b'"])  # a credentials line could not hold it


def test_password_from_the_environment_wins(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with secure_router(cfg, tmp_path) as router:
        wrong = write_credentials(tmp_path / "wrong", {"intero": "stale"})
        line = next(
            x for x in router.credentials.read_text().splitlines() if x.startswith("intero:")
        )
        monkeypatch.setenv(PASSWORD_ENV, line.split(":", 1)[1])
        bus_cfg = dataclasses.replace(cfg.bus, user="intero", credentials_file=str(wrong))
        open_session(bus_cfg, connect=[router.endpoint]).close()


def test_generated_credentials_are_private_and_random(tmp_path: Path) -> None:
    passwords = new_passwords(IDENTITIES)
    path = write_credentials(tmp_path / "c", passwords)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert len(set(passwords.values())) == len(IDENTITIES)
    assert all(len(p) >= 32 and ":" not in p for p in passwords.values())
    with pytest.raises(FileExistsError):  # never overwritten
        write_credentials(path, passwords)


# --- access control --------------------------------------------------------------------


def test_the_secured_config_is_the_plain_one_plus_auth_and_default_deny() -> None:
    secure = zenoh.Config.from_file(str(SECURE_JSON5))
    plain = zenoh.Config.from_file(str(CONFIG_DIR / "zenoh" / "router.json5"))
    for key in ("mode", "listen/endpoints", "scouting/multicast/enabled", "timestamping/enabled"):
        assert secure.get_json(key) == plain.get_json(key), key
    acl = json.loads(secure.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    users = {u for s in acl["subjects"] for u in s["usernames"]}
    assert users == set(IDENTITIES)


def test_monitor_hears_the_world_but_its_commands_never_arrive(cfg: Config, tmp_path: Path) -> None:
    with secure_router(cfg, tmp_path) as router, contextlib.ExitStack() as stack:
        physics = signed_in(stack, cfg, router, "physics")
        camera = signed_in(stack, cfg, router, "camera")
        proprio = signed_in(stack, cfg, router, "proprio")
        monitor = signed_in(stack, cfg, router, "monitor")
        states = monitor.subscribe("physics/state", Subscription(PhysicsState, latest=False))
        paddle, eye = physics.tap(PADDLE), camera.tap(EYE)
        monitor.declare_token()
        physics.declare_token()
        time.sleep(SETTLE_S)
        for i in range(20):
            physics.publish("physics/state", make_state(t=0.01 * i))
            monitor.put_raw(PADDLE, b"monitor")
            monitor.put_raw(EYE, b"monitor")
            proprio.put_raw(PADDLE, b"proprio")  # the control: a player's commands arrive
            time.sleep(0.01)
        time.sleep(SETTLE_S)

        assert len(monitor.receive(states)) >= 15  # subscribing works for the monitor
        assert senders(paddle) == {"proprio"}
        assert senders(eye) == set()
        # Nor may it hold a liveliness token (a service may).
        assert set(proprio.alive()) == {"physics"}


def test_only_the_players_command_the_paddle_and_only_sensory_the_eye(
    cfg: Config, tmp_path: Path
) -> None:
    """Every identity puts on both command topics; the router's own subscriber (no access
    control applies to the router's session) hears what got in."""
    with secure_router(cfg, tmp_path) as router, contextlib.ExitStack() as stack:
        local = Bus(router.session, cfg.bus.prefix, "test")
        stack.callback(local.close)
        taps = {PADDLE: local.tap(PADDLE), EYE: local.tap(EYE)}
        buses = {user: signed_in(stack, cfg, router, user) for user in IDENTITIES}
        time.sleep(SETTLE_S)
        for _ in range(5):
            for user, bus in buses.items():
                for topic in taps:
                    bus.put_raw(topic, user.encode())
            time.sleep(0.02)
        time.sleep(SETTLE_S)
        assert senders(taps[PADDLE]) == {"proprio", "baseline"}
        assert senders(taps[EYE]) == {"sensory"}


def test_the_agent_identities_never_receive_the_true_state(cfg: Config, tmp_path: Path) -> None:
    """physics puts the true state and events and the player's senses; every identity
    subscribes to all four. The agent's levels receive the senses only; the world's
    renderer, the baselines and the monitor receive everything."""
    topics = (*TRUE_STATE_TOPICS, "physics/sense", "physics/score")
    with secure_router(cfg, tmp_path) as router, contextlib.ExitStack() as stack:
        physics = signed_in(stack, cfg, router, "physics")
        readers = {
            user: signed_in(stack, cfg, router, user) for user in IDENTITIES if user != "physics"
        }
        taps = {(user, t): bus.tap(t) for user, bus in readers.items() for t in topics}
        time.sleep(SETTLE_S)
        for _ in range(10):
            for topic in topics:
                physics.put_raw(topic, b"physics")
            time.sleep(0.01)
        time.sleep(SETTLE_S)
        heard = {key: len(tap.drain()) for key, tap in taps.items()}
    for (user, topic), count in heard.items():
        denied = user in AGENT_SERVICES and topic in TRUE_STATE_TOPICS
        assert (count == 0) if denied else (count >= 8), (user, topic, count)


# --- TLS -------------------------------------------------------------------------------


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def _ca(tmp: Path, name: str) -> tuple[Path, Path]:
    """A throwaway self-signed certificate authority: (certificate, key)."""
    cert, key = tmp / f"{name}.pem", tmp / f"{name}.key"
    _openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-days", "2", "-subj", f"/CN={name}", "-keyout", str(key), "-out", str(cert),
        "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign",
    )  # fmt: skip
    return cert, key


def make_certificates(tmp: Path) -> dict[str, Path]:
    """A CA, a router certificate it signs for 127.0.0.1 and localhost, and another CA."""
    ca, ca_key = _ca(tmp, "ca")
    other, _ = _ca(tmp, "other-ca")
    cert, key, csr, ext = (tmp / f"router.{x}" for x in ("pem", "key", "csr", "ext"))
    _openssl(
        "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-subj", "/CN=localhost", "-keyout", str(key), "-out", str(csr),
    )  # fmt: skip
    # Clients check the name they dialled against the certificate: an IP needs an IP SAN.
    ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth\n")
    _openssl(
        "x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key),
        "-CAcreateserial", "-days", "2", "-extfile", str(ext), "-out", str(cert),
    )  # fmt: skip
    return {"ca": ca, "other_ca": other, "cert": cert, "key": key}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_tls_link_with_the_right_ca_works_and_any_other_is_refused(
    cfg: Config, tmp_path: Path
) -> None:
    certs = make_certificates(tmp_path)
    tls = {"tls_certificate": str(certs["cert"]), "tls_private_key": str(certs["key"])}
    with secure_router(cfg, tmp_path, scheme="tls", **tls) as router, contextlib.ExitStack() as st:
        trusted = {"tls_root_ca": str(certs["ca"])}
        physics = signed_in(st, cfg, router, "physics", **trusted)
        proprio = signed_in(st, cfg, router, "proprio", **trusted)
        paddle = physics.tap(PADDLE)
        time.sleep(SETTLE_S)
        for _ in range(5):
            proprio.put_raw(PADDLE, b"proprio")
        time.sleep(SETTLE_S)
        assert senders(paddle) == {"proprio"}  # auth and access control ride on TLS too

        for root_ca in (str(certs["other_ca"]), ""):  # a stranger's CA; the system's roots
            with pytest.raises(BusError, match="Unable to connect"):
                signed_in(st, cfg, router, "proprio", tls_root_ca=root_ca)


# --- aifpong up --secure ---------------------------------------------------------------


def _stderr_line_with(proc: subprocess.Popen, words: str, timeout: float) -> str:
    """The first line of the child's stderr holding ``words`` (fails at the timeout)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stderr], [], [], 0.5)
        if ready:
            line = proc.stderr.readline().decode(errors="replace")
            if words in line:
                return line
            assert line or proc.poll() is None, "up ended early"
    pytest.fail(f"no {words!r} on up's stderr within {timeout} s")


def _service_procs(
    up: subprocess.Popen, names: set[str], timeout: float
) -> dict[str, psutil.Process]:
    """The `aifpong run NAME` children of up, by service name, once all have started."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = {}
        for proc in psutil.Process(up.pid).children():
            with contextlib.suppress(psutil.NoSuchProcess):
                cmd = proc.cmdline()
                if "run" in cmd and cmd[cmd.index("run") + 1] in names:
                    found[cmd[cmd.index("run") + 1]] = proc
        if set(found) == names:
            return found
        time.sleep(0.2)
    pytest.fail(f"up did not start {names}")


def test_up_secure_plays_with_per_service_identities(cfg: Config, children: Children) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    up = children.start(
        "--set", f'bus.connect=["{endpoint}"]', "--set", "opponent.speed=0.35",
        "up", "--secure", "--services", "physics,baseline", "--duration", "20",
        "--no-monitor", "--listen", endpoint, stdout=subprocess.PIPE,
    )  # fmt: skip
    line = _stderr_line_with(up, "credentials in", timeout=20)
    credentials = Path(line.rsplit("credentials in ", 1)[1].strip())
    assert stat.S_IMODE(credentials.stat().st_mode) == 0o600
    assert stat.S_IMODE(credentials.parent.stat().st_mode) == 0o700
    lines = dict(x.split(":", 1) for x in credentials.read_text().splitlines())
    assert set(lines) == {"physics", "baseline", "monitor"}

    procs = _service_procs(up, {"physics", "baseline"}, timeout=20)
    for name, proc in procs.items():
        password = proc.environ()[PASSWORD_ENV]  # each child's own password, by environment
        assert password == lines[name]
        assert f"bus.user='{name}'" in proc.cmdline()
        for other in (psutil.Process(up.pid), *procs.values()):
            assert password not in " ".join(other.cmdline())

    # The read-only identity, from the run's monitor file: the world's states show the
    # player's commands arriving (cmd_fresh).
    monitor_cfg = dataclasses.replace(
        cfg.bus, user="monitor", credentials_file=str(credentials.parent / "monitor.credentials")
    )
    with connected_bus(monitor_cfg, "monitor", connect=[endpoint]) as monitor:
        states = monitor.tap("physics/state")
        deadline = time.monotonic() + 10
        fresh = False
        while not fresh and time.monotonic() < deadline:
            time.sleep(0.2)
            fresh = any(decode(item[1]).cmd_fresh for item in states.drain())
        assert fresh, "the monitor saw no state with a fresh paddle command"

    out, err = up.communicate(timeout=60)
    assert up.returncode == 0, err.decode(errors="replace")[-3000:]
    summary = json.loads(out.decode())
    assert summary["ok"] is True
    assert summary["secure"]["generated"] is True
    assert summary["secure"]["identities"] == ["baseline", "monitor", "physics"]
    for service in summary["services"].values():
        assert service["alive"] is True and service["restarts"] == 0
    # What physics received through the access control: the player's commands, at its rate.
    assert summary["services"]["physics"]["in_hz"][PADDLE] > 0.8 * cfg.baseline.rate_hz
    assert summary["hits"] >= 1
    assert not credentials.parent.exists()  # the run's secrets go with the run


def test_under_up_secure_a_proprio_probe_hears_its_senses_but_no_true_state(
    cfg: Config, children: Children, tmp_path: Path
) -> None:
    """While `up --secure` plays, a session signed in as proprio subscribes to the world's
    true state and to the player's senses: the senses arrive, the truth never does (the
    monitor, the control, hears both). And `--secure` refuses the oracle evidence, which
    would need the truth."""
    credentials = write_credentials(tmp_path / "credentials", new_passwords(IDENTITIES))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    up = children.start(
        "--set", f'bus.connect=["{endpoint}"]', "--set", f"bus.credentials_file='{credentials}'",
        "up", "--secure", "--services", "physics,baseline", "--duration", "12",
        "--no-monitor", "--listen", endpoint, stdout=subprocess.PIPE,
    )  # fmt: skip
    _service_procs(up, {"physics", "baseline"}, timeout=20)

    def bus_of(user: str) -> BusConfig:
        return dataclasses.replace(cfg.bus, user=user, credentials_file=str(credentials))

    with (
        connected_bus(bus_of("proprio"), "probe", connect=[endpoint]) as probe,
        connected_bus(bus_of("monitor"), "monitor", connect=[endpoint]) as monitor,
    ):
        probed = {topic: probe.tap(topic) for topic in (*TRUE_STATE_TOPICS, "physics/sense")}
        control = monitor.tap("physics/state")
        time.sleep(5.0)
        heard = {topic: len(tap.drain()) for topic, tap in probed.items()}
        watched = len(control.drain())
    out, err = up.communicate(timeout=60)
    assert up.returncode == 0, err.decode(errors="replace")[-3000:]
    assert json.loads(out.decode())["hits"] >= 1  # the match played meanwhile
    assert watched > 100 and heard["physics/sense"] > 100, (watched, heard)
    assert heard["physics/state"] == heard["physics/event"] == 0, heard

    refused_oracle = run_aifpong(
        "--set", "proprio.evidence='oracle'", "up", "--secure", "--services",
        "physics,proprio", "--duration", "1", "--no-monitor",
    )  # fmt: skip
    assert refused_oracle.returncode == 2 and "proprio.evidence='oracle'" in refused_oracle.stderr


def test_up_secure_refuses_missing_or_incomplete_credentials(tmp_path: Path) -> None:
    partial = write_credentials(tmp_path / "partial", {"physics": "pw"})
    for path, words in (
        (tmp_path / "missing", "cannot read"),
        (partial, "no password for baseline"),
    ):
        result = run_aifpong(
            "--set", f"bus.credentials_file='{path}'", "up", "--secure",
            "--services", "physics,baseline", "--duration", "1", "--no-monitor",
        )  # fmt: skip
        assert result.returncode == 2, result.stderr
        assert "bus.credentials_file" in result.stderr and words in result.stderr
        assert result.stdout == ""
