"""Level 4's checkpoints: what it learned, kept on disk while it plays (the node's shell).

A folder of counts files ``counts-<seq>.npz`` (seq counting up, zero-padded), each written
whole or not at all (:meth:`.model.Counts.save`: a temporary file, fsync, rename, the
folder fsynced), the newest KEEP kept. A restarted level 4 resumes from the newest one it
can read: a checkpoint that is truncated, unreadable or of another grid is refused, naming
it, and the one before is tried.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

from . import model as m

log = logging.getLogger("aifpong.intero")

# Checkpoints kept: the newest and two before it, so one spoiled file never costs more than
# one checkpoint interval of play.
KEEP = 3
NAME = re.compile(r"^counts-(\d+)\.npz$")


@dataclass(frozen=True)
class Resumed:
    """Counts read back from a checkpoint: the file, its sim time and steps, and the files
    refused on the way (newer ones that could not be read)."""

    counts: m.Counts
    path: Path
    t: float
    steps: int
    refused: tuple[str, ...]


class Checkpoints:
    """The checkpoint folder of one level 4 (see the module docstring)."""

    def __init__(self, folder: str | Path, bins: m.Bins) -> None:
        self.folder = Path(folder)
        self.bins = bins
        self.folder.mkdir(parents=True, exist_ok=True)
        self.written = 0
        self.last: Path | None = None

    def files(self) -> list[Path]:
        """The checkpoint files, oldest first (by their sequence number)."""
        found = [(int(g.group(1)), p) for p in self.folder.iterdir() if (g := NAME.match(p.name))]
        return [p for _, p in sorted(found)]

    def write(self, counts: m.Counts, t: float, steps: int) -> Path:
        """Save counts as the next checkpoint (sim time t, steps of play), then drop all but
        the newest KEEP."""
        files = self.files()
        seq = int(NAME.match(files[-1].name).group(1)) + 1 if files else 1
        path = self.folder / f"counts-{seq:08d}.npz"
        counts.save(path, t=t, steps=steps)
        self.written += 1
        self.last = path
        for old in self.files()[:-KEEP]:
            old.unlink(missing_ok=True)
        return path

    def newest(self) -> Resumed | None:
        """The newest checkpoint that reads as this grid's counts, or None (no checkpoint,
        or none readable). Each one refused is logged with its reason."""
        refused: list[str] = []
        for path in reversed(self.files()):
            try:
                counts = m.Counts.load(path, self.bins)
                t, steps = m.Counts.stamp(path)
            except ValueError as exc:
                log.warning("intero: checkpoint refused: %s", exc)
                refused.append(str(exc))
                continue
            return Resumed(counts, path, t, steps, tuple(refused))
        return None
