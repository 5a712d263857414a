"""Level 4's learning is kept: checkpoints written whole, rotated, refused when spoiled or
foreign (the one before used), taken every checkpoint_s of play; and, under `up`, an intero
killed with SIGKILL after it has learned resumes from its newest checkpoint, having lost at
most one interval of play, and a clean stop checkpoints what it learned to the end."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import Children, free_port
from test_e2e import own_bus
from test_faults import Heard, up_summary, wait_until

from services.intero import model as m
from services.intero.checkpoints import KEEP, Checkpoints
from services.intero.core import InteroCore
from shared.config import Config, load_config
from shared.messages import InteroBelief, ProprioBelief


@pytest.fixture(scope="module")
def small() -> tuple[Config, m.Bins]:
    cfg = load_config(overrides=["intero.x_bins=3", "intero.y_bins=2", "intero.headings=4"])
    return cfg, m.Bins.of(cfg.physics, cfg.intero)


def learned(cfg: Config, bins: m.Bins, k: int) -> m.Counts:
    """Rules' counts with k hits learned at one cell (so each k gives other counts)."""
    counts = m.Counts.initial(bins, cfg.physics, cfg.intero)
    one = np.eye(bins.n_paddle)[1]
    for _ in range(k):
        counts.learn(np.eye(3)[m.HIT], np.eye(bins.n_states)[0], one, one, None, 1.0)
    return counts


def test_checkpoints_rotate_and_the_newest_is_resumed(small, tmp_path: Path) -> None:
    """Each write is a new file; only the newest KEEP stay; the newest reads back equal
    (digest and arrays) with its sim time and steps."""
    cfg, bins = small
    ck = Checkpoints(tmp_path / "intero", bins)
    for k in range(KEEP + 2):
        ck.write(learned(cfg, bins, k), t=1.5 * k, steps=10 * k)
    files = ck.files()
    assert len(files) == KEEP and files[-1].name == f"counts-{KEEP + 2:08d}.npz"
    got = ck.newest()
    want = learned(cfg, bins, KEEP + 1)
    assert got.path == files[-1] and got.t == 1.5 * (KEEP + 1) and got.steps == 10 * (KEEP + 1)
    assert got.counts.digest() == want.digest() and np.array_equal(got.counts.a, want.a)
    assert not list(tmp_path.glob("intero/.*.tmp"))  # no temporary left behind


def test_a_truncated_or_foreign_checkpoint_is_refused_and_the_one_before_used(
    small, tmp_path: Path
) -> None:
    """The newest cut short, then one from another grid: each refused, naming the file,
    and the newest good one resumed."""
    cfg, bins = small
    ck = Checkpoints(tmp_path, bins)
    good = ck.write(learned(cfg, bins, 1), t=2.0, steps=5)
    other = m.Bins.of(cfg.physics, dataclasses.replace(cfg.intero, y_bins=3))
    foreign_counts = m.Counts.initial(other, cfg.physics, dataclasses.replace(cfg.intero, y_bins=3))
    foreign = ck.write(foreign_counts, t=3.0, steps=6)
    cut = ck.write(learned(cfg, bins, 2), t=4.0, steps=7)
    cut.write_bytes(cut.read_bytes()[:200])
    got = ck.newest()
    assert got.path == good and got.t == 2.0
    assert len(got.refused) == 2
    assert str(cut) in got.refused[0] and str(foreign) in got.refused[1]
    assert "counts for grid" in got.refused[1]


def test_an_older_counts_format_is_refused_by_name(small, tmp_path: Path) -> None:
    """A counts file without this build's format number (an older hit mapping) is refused."""
    cfg, bins = small
    counts = learned(cfg, bins, 0)
    path = tmp_path / "old.npz"
    np.savez(path, a=counts.a, flat=np.array(counts.flat), shape=np.array(counts.shape))
    with pytest.raises(ValueError, match=f"{path}: counts format 1"):
        m.Counts.load(path, bins)


def belief(t: float) -> ProprioBelief:
    mean = np.zeros(8)
    mean[:4] = [-0.6, 0.1, -1.5, 0.3]
    return ProprioBelief(
        t=t,
        mean=mean,
        cov=np.eye(8) * 1e-4,
        y_star=0.0,
        target_source="prediction",
        free_energy=0.0,
        action=0.0,
        ball_seen=True,
        evidence_age_s=0.0,
        pred_t=np.zeros(0),
        pred_mean=np.zeros((0, 2)),
        pred_cov=np.zeros((0, 2, 2)),
    )


def test_a_checkpoint_is_due_every_interval_of_play() -> None:
    """checkpoint_due: not before play, then every checkpoint_s of the beliefs' sim time."""
    core = InteroCore(load_config(overrides=["intero.checkpoint_s=1.0"]))
    assert not core.checkpoint_due()
    due = []
    for k in range(16):
        t = 10.0 + 0.2 * k
        core.handle("proprio/belief", belief(t))
        core.tick(t)
        if core.checkpoint_due():
            due.append(round(t, 6))
            core.checkpointed()
    assert due == [11.0, 12.0, 13.0]
    never = InteroCore(load_config(overrides=["intero.checkpoint_s=0"]))
    never.handle("proprio/belief", belief(1.0))
    never.tick(1.0)
    assert not never.checkpoint_due()


# --- under `up`: SIGKILL and a clean stop -------------------------------------------------

CHECKPOINT_S = 1.0


@pytest.mark.e2e
def test_intero_killed_with_sigkill_resumes_from_its_newest_checkpoint(
    cfg: Config, children: Children, tmp_path: Path
) -> None:
    """Levels 3+4 on the true ball under `up`: once intero has learned (its counts'
    digest differs from the prior's) and checkpointed, SIGKILL it. The restarted intero
    resumes from the newest checkpoint in the run's folder (its stats say which), holds
    exactly those counts (digest), and the play lost is at most checkpoint_s (plus a step
    of level 4). A clean stop of `up` then checkpoints the counts to its last step."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_dir = tmp_path / "run"
    proc = children.start(
        "--set",
        f'bus.connect=["{endpoint}"]',
        "--set",
        "proprio.evidence='oracle'",
        "--set",
        f"intero.checkpoint_s={CHECKPOINT_S}",
        "up",
        "--services",
        "physics,proprio,intero",
        "--duration",
        "600",
        "--no-monitor",
        "--listen",
        endpoint,
        "--run-dir",
        str(run_dir),
        stdout=subprocess.PIPE,
    )
    folder = run_dir / "intero"
    with own_bus(cfg, endpoint, retry_s=20) as bus:
        h = Heard(bus)
        try:
            _kill_and_resume(cfg, h, folder)
            time.sleep(2.0)
            summary, _ = up_summary(proc)  # a clean stop: intero checkpoints its last step
            last_t = max(b.t for _, b in h.valid("intero/belief") if isinstance(b, InteroBelief))
        finally:
            h.close()
    final = Checkpoints(folder, m.Bins.of(cfg.physics, cfg.intero)).newest()
    assert final.t >= last_t - 0.2 - 1e-9, (final.t, last_t)
    assert summary["run_dir"] == str(run_dir.resolve())
    assert summary["services"]["intero"]["restarts"] == 1


def _kill_and_resume(cfg: Config, h: Heard, folder: Path) -> None:
    """Wait until intero has learned and checkpointed, SIGKILL it, check its return."""
    bins = m.Bins.of(cfg.physics, cfg.intero)
    prior = InteroCore(load_config(overrides=["proprio.evidence='oracle'"])).counts.digest()

    def learned_and_kept():
        s = h.stats("intero")
        ok = s and s[-1].extra["counts_digest"] != prior and s[-1].extra["checkpoint_t"]
        return s[-1] if ok and len(list(folder.glob("counts-*.npz"))) >= 2 else None

    last = wait_until(learned_and_kept, 90.0, step_s=0.2)
    assert last is not None, "intero never learned and checkpointed"
    pid = last.extra["pid"]
    os.kill(pid, signal.SIGKILL)
    killed = time.time()
    heard_t = max(b.t for _, b in h.valid("intero/belief") if isinstance(b, InteroBelief))
    newest = Checkpoints(folder, bins).files()[-1]

    def back():
        return [s for s in h.stats("intero", killed) if s.extra["pid"] != pid]

    fresh = wait_until(back, 30.0, step_s=0.2)
    assert fresh, "intero did not come back"
    extra = fresh[0].extra
    assert extra["resumed_from"] == str(newest)
    assert extra["resumed_digest"] == m.Counts.load(newest, bins).digest()
    assert heard_t - extra["resumed_t"] <= CHECKPOINT_S + 0.2 + 1e-9, (heard_t, extra)
    assert extra["checkpoints_refused"] == []
