"""What the bench's sections share: services on a real router, and recorded messages
replayed through a core to time a level's whole step."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from typing import Any

from shared.config import Config


@contextlib.contextmanager
def running_services(cfg: Config, names: Sequence[str], config_args: list[str]) -> Iterator[Any]:
    """A router in this process and ``names`` as ``aifpong run`` subprocesses connected to
    it; yields this process's Bus on it. Everything is stopped at the end."""
    from shared.bus import Bus, open_router, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(cfg.bus, listen=[endpoint])
    session = open_session(cfg.bus, connect=[endpoint])
    bus = Bus(session, cfg.bus.prefix, "bench")
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "aifpong.cli", *config_args, "run", name, "--connect", endpoint],
            stdout=subprocess.DEVNULL,
            start_new_session=True,
        )
        for name in names
    ]
    try:
        yield bus
    finally:
        for proc in procs:
            stop(proc)
        bus.close()
        session.close()
        router.close()


def stop(proc: subprocess.Popen) -> None:
    """End a subprocess started in its own session: SIGTERM its group, SIGKILL after 5 s."""
    if proc.poll() is None:
        os.killpg(proc.pid, 15)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def oracle_evidence(cfg: Config) -> Config:
    """cfg with level 3 on the true ball (proprio.evidence = oracle): the level benches
    record real play without the camera and level 2."""
    return dataclasses.replace(cfg, proprio=dataclasses.replace(cfg.proprio, evidence="oracle"))


def replay_seconds(core: Any, topic: str, schema: type, payloads: list[bytes]) -> float:
    """Mean wall seconds per payload for a core fed recorded messages: decode, handle,
    tick at the message's t, encode what it returns (a level's whole step)."""
    from shared.messages import decode, encode

    start = time.perf_counter()
    for payload in payloads:
        msg = decode(payload, schema)
        core.handle(topic, msg)
        for _topic, out in core.tick(msg.t):
            encode(out)
    return (time.perf_counter() - start) / len(payloads)
