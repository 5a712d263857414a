"""Shared fixtures: the validated default config and a real in-process Zenoh router."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from shared.bus import open_router
from shared.config import Config, load_config
from shared.messages import PhysicsState

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def cfg() -> Config:
    return load_config()


@contextlib.contextmanager
def in_process_router(cfg: Config) -> Iterator[str]:
    """A Zenoh router in this process on a free loopback port; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_router(cfg.bus, listen=[endpoint])
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def router(cfg: Config) -> Iterator[str]:
    """A Zenoh router in this process on a free loopback port; yields its endpoint."""
    with in_process_router(cfg) as endpoint:
        yield endpoint


def run_aifpong(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """Run `aifpong ARGS` to completion in the repository, capturing its text output."""
    return subprocess.run(
        [sys.executable, "-m", "aifpong.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


class Children:
    """`aifpong` subprocesses in their own sessions; their groups are ended at the close
    (SIGTERM, then SIGKILL after a grace period), whatever the test did."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, *args: str, stdout: Any = subprocess.DEVNULL, text: bool = False):
        proc = subprocess.Popen(
            [sys.executable, "-m", "aifpong.cli", *args],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=stdout,
            stderr=subprocess.PIPE,
            text=text,
            start_new_session=True,
        )
        self.procs.append(proc)
        return proc

    def start_text(self, *args: str) -> subprocess.Popen:
        """Start with stdout and stderr as text pipes (for tools that print lines)."""
        return self.start(*args, stdout=subprocess.PIPE, text=True)

    def close(self) -> None:
        for proc in self.procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 5
        for proc in self.procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


@pytest.fixture
def children() -> Iterator[Children]:
    group = Children()
    try:
        yield group
    finally:
        group.close()


def make_state(
    t: float,
    ball: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0),
    player_y: float = 0.0,
    opponent_y: float = 0.0,
) -> PhysicsState:
    """A PhysicsState at sim time t; ball as (x, y) or (x, y, vx, vy), paddles at rest x."""
    ball4 = np.zeros(4)
    ball4[: len(ball)] = ball
    return PhysicsState(
        t=t,
        ball=ball4,
        player=np.array([-1.3, player_y, 0.0, 0.0]),
        opponent=np.array([1.3, opponent_y, 0.0, 0.0]),
        score_player=0,
        score_opponent=0,
        serve=1,
        rally_hits=0,
        rally_touches=0,
        in_play=True,
        cmd_t=-1.0,
        cmd_fresh=False,
    )


# The small vision model's training keys: a process given the model must run under them too,
# or it refuses the model as trained under another configuration. The slow opponent (it
# misses now and then) lets the end-to-end tests see points scored within seconds.
SMALL_VISION = ["vision.segment_frames=100", "vision.train_frames=300", "opponent.speed=0.35"]


@pytest.fixture(scope="session")
def small_vision_model():
    """(model, summary): weak models trained on 300 real-pipeline frames (segments of 100),
    their confusions measured on 40 held-out frames; shared by the tests that need one."""
    from aifpong import vision

    small = load_config(overrides=SMALL_VISION)
    return vision.train_and_measure(small, test_frames=40)


def small_vision_settings(model_file: Path) -> list[str]:
    """`--set` options that make a service use the small model saved at model_file."""
    sets = [f"vision.model_path='{model_file}'", *SMALL_VISION]
    return [arg for s in sets for arg in ("--set", s)]
