"""`aifpong sweep`: a grid of ``--set`` values x agents x seeds, each point an independent
lockstep run on Ray.

A run is exactly what ``aifpong sim`` plays: :func:`aifpong.match.simulate` (through
:func:`aifpong.match.run_variant` for a ``sim --compare`` variant name) under the
configuration that ``--config`` and ``--set`` make, with the grid point's own
``section.key=value`` settings laid over them by the same :func:`shared.config.load_config`.
Runs are deterministic, so a run gives the same numbers locally, under Ray, and under
``aifpong sim``; only ``wall_seconds`` differs.

The module has a pure core, testable without Ray: the grid's syntax (:func:`parse_axis`,
:func:`parse_seeds`, :func:`parse_agents`), its expansion into runs with a validated config
per point (:func:`plan_sweep`), the rows (:func:`row_of`), and the summary over seeds with
Student-t confidence intervals (:func:`t_interval`, :func:`summarize`). The imperative shell
connects to Ray (a local instance by default, a cluster with ``--address`` or
``RAY_ADDRESS``), submits every run as a task that Ray retries when its worker dies, shows
progress, and writes the rows, the table and a figure per swept key.

``aifpong sim --compare`` is a sweep of one grid point (:func:`point_plan`: its variants x
its seed), run by the same engine (:func:`run_plan_on_ray`), or without Ray by
:func:`run_plan_locally` in local worker processes.

Ray is an optional extra (``pip install -e '.[sweep]'``); it is imported only when a sweep
runs.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import csv
import dataclasses
import itertools
import json
import logging
import math
import os
import socket
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from aifpong.match import AIF_AGENT, SEED_MAX, VARIANTS, run_variant, simulate
from aifpong.options import non_negative_integer, positive_integer
from shared.config import Config, ConfigError, load_config, parse_override

log = logging.getLogger("aifpong.sweep")

INSTALL_HINT = "pip install -e '.[sweep]'"
# The keys every run's seed sets (aifpong.match.with_seed): swept by --seeds, never by --grid.
SEED_KEYS = ("physics.seed", "baseline.seed", "proprio.oracle_seed")
# The result fields summarised per grid cell, with their table headings.
METRICS = {
    "hit_rate": "hit rate",
    "mean_hits_per_rally": "hits/rally",
    "ball_rmse_m": "ball RMSE",
    "gaze_on_ball_rate": "gaze on ball",
}
FIGURE_METRIC = "hit_rate"
CONFIDENCE = 0.95
OUT_SUFFIXES = (".jsonl", ".csv")
# Fault injection for the tests: a marker file's path. The first run attempt of the sweep to
# create the file ends its worker process, as a crash would; Ray's retry must finish the run.
DIE_ONCE_ENV = "AIFPONG_SWEEP_DIE_ONCE"
LOCAL_OBJECT_STORE_MB = 256  # results are small dicts: a local Ray needs little shared memory
RETRIES = 3  # times Ray reruns a run whose worker died, unless told otherwise
COMMAND = "aifpong sweep"  # how the engine's lines on stderr begin, unless told otherwise


class GridError(ValueError):
    """A sweep that cannot run as asked (its message names the offending option)."""


# --- the grid: syntax -----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Setting:
    """One ``section.key=value`` of a grid point: the text as given, the value as the
    validated config holds it (compared and hashed by key and text only)."""

    key: str
    text: str
    value: Any = dataclasses.field(compare=False)

    @property
    def override(self) -> str:
        """The setting as a ``--set`` override."""
        return f"{self.key}={self.text}"


@dataclasses.dataclass(frozen=True)
class Axis:
    """One swept key and its values, in the order given."""

    key: str
    settings: tuple[Setting, ...]


Point = tuple[Setting, ...]


def split_values(text: str) -> list[str]:
    """``text`` cut at the commas outside brackets, braces and quoted strings (so a TOML
    list or a quoted string holding commas stays one value); each piece stripped."""
    pieces, depth, quote, start, i = [], 0, "", 0, 0
    while i < len(text):
        ch = text[i]
        if quote:
            if ch == "\\" and quote == '"':
                i += 1  # an escaped character of a basic string
            elif ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            pieces.append(text[start:i])
            start = i + 1
        i += 1
    if quote or depth:
        raise GridError(f"unbalanced quotes or brackets in {text!r}")
    pieces.append(text[start:])
    return [p.strip() for p in pieces]


def parse_axis(text: str) -> Axis:
    """``--grid section.key=v1,v2,...`` -> an Axis; each value parsed as ``--set`` parses
    it (:func:`shared.config.parse_override`: TOML, bare words as strings). Refuses a
    malformed key, the seed keys, an empty or repeated value."""
    if "=" not in text:
        raise GridError(f"--grid {text!r} must look like section.key=value1,value2,...")
    key, raw = (part.strip() for part in text.split("=", 1))
    parts = key.split(".")
    if len(parts) != 2 or not all(parts):
        raise GridError(f"--grid {text!r}: the key must be section.key, got {key!r}")
    if key in SEED_KEYS:
        raise GridError(f"--grid {key}: every run's seeds come from --seeds, not the grid")
    if not raw:
        raise GridError(f"--grid {key}= names no values: give value1,value2,...")
    try:
        pieces = split_values(raw)
    except GridError as exc:
        raise GridError(f"--grid {key}: {exc}") from None
    if not all(pieces):
        raise GridError(f"--grid {text!r}: an empty value between commas")
    settings = tuple(Setting(key, p, parse_override(f"{key}={p}")[1]) for p in pieces)
    values = [s.value for s in settings]
    repeated = [s.text for i, s in enumerate(settings) if s.value in values[:i]]
    if repeated:
        raise GridError(f"--grid {key}: value {repeated[0]} is given twice")
    return Axis(key, settings)


def parse_seeds(text: str) -> tuple[int, ...]:
    """``0-3``, ``0,2,7`` or ``0-3,10-11`` -> the seeds in that order (ranges inclusive);
    each in [0, SEED_MAX], none twice."""
    seeds: list[int] = []
    for piece in (p.strip() for p in text.split(",")):
        lo, sep, hi = piece.partition("-")
        try:
            first, last = int(lo), int(hi if sep else lo)
        except ValueError:
            raise GridError(
                f"--seeds {text!r}: {piece!r} is not a seed or a range like 0-3"
            ) from None
        if not 0 <= first <= last <= SEED_MAX:
            raise GridError(
                f"--seeds {text!r}: {piece!r} is not a range lo-hi with 0 <= lo <= hi <= {SEED_MAX}"
            )
        seeds.extend(range(first, last + 1))
    if len(set(seeds)) != len(seeds):
        raise GridError(f"--seeds {text!r} names a seed twice")
    return tuple(seeds)


def known_agents() -> tuple[str, ...]:
    """What a run can play: the ``sim --compare`` variants (which include the baselines)
    and the plain agents of ``sim --agent`` (``aif``: the levels the config's
    proprio.evidence allows)."""
    from services.baseline.core import AGENTS

    return tuple(dict.fromkeys([*VARIANTS, *AGENTS, AIF_AGENT]))


def parse_agents(text: str, known: Sequence[str]) -> tuple[str, ...]:
    """``aif-oracle,tracker`` -> the names in that order; each known, none twice."""
    names = [n.strip() for n in text.split(",")]
    if not all(names):
        raise GridError(f"--agents {text!r}: an empty name between commas")
    unknown = [n for n in names if n not in known]
    if unknown:
        raise GridError(f"--agents: unknown {', '.join(unknown)}; known: {', '.join(known)}")
    if len(set(names)) != len(names):
        raise GridError(f"--agents {text!r} names an agent twice")
    return tuple(names)


# --- the grid: expansion into runs ------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Run:
    """One run of the sweep: a grid point, an agent, a seed."""

    index: int
    point: Point
    agent: str
    seed: int
    serves: int

    def describe(self) -> str:
        settings = " ".join(s.override for s in self.point)
        return f"#{self.index} {self.agent} seed {self.seed}" + (f" {settings}" if settings else "")


@dataclasses.dataclass(frozen=True)
class Plan:
    """A validated sweep: its axes, its runs in order, the config of every grid point."""

    axes: tuple[Axis, ...]
    runs: tuple[Run, ...]
    configs: dict[Point, Config]

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(a.key for a in self.axes)


def config_value(cfg: Config, key: str) -> Any:
    """The value of ``section.key`` in cfg."""
    section, name = key.split(".")
    return getattr(getattr(cfg, section), name)


def _load(config_path: str | None, overrides: Sequence[str], point: Point) -> Config:
    """The config of a grid point: the file, the --set overrides, then the point's
    settings, through the one loader every command uses."""
    return load_config(config_path, [*overrides, *(s.override for s in point)])


def validated_axis(axis: Axis, config_path: str | None, overrides: Sequence[str]) -> Axis:
    """The axis with each value checked alone against the base config (GridError naming
    the value: unknown key, wrong type, out of range) and held as that config holds it
    (e.g. 2 as 2.0 for a float key)."""
    settings = []
    for s in axis.settings:
        try:
            cfg = _load(config_path, overrides, (s,))
        except ConfigError as exc:
            raise GridError(f"--grid {s.override}: {exc}") from None
        settings.append(Setting(s.key, s.text, config_value(cfg, s.key)))
    return Axis(axis.key, tuple(settings))


def _override_keys(overrides: Sequence[str]) -> set[str]:
    keys = set()
    for text in overrides:
        with contextlib.suppress(ConfigError):
            keys.add(".".join(k.strip() for k in parse_override(text)[0]))
    return keys


def parse_axes(
    texts: Sequence[str], config_path: str | None, overrides: Sequence[str]
) -> tuple[Axis, ...]:
    """The validated axes of the --grid options: each key swept once, none also --set."""
    axes = [parse_axis(t) for t in texts]
    keys = [a.key for a in axes]
    twice = sorted({k for k in keys if keys.count(k) > 1})
    if twice:
        raise GridError(f"--grid {twice[0]} is given twice: list all its values in one --grid")
    both = sorted(set(keys) & _override_keys(overrides))
    if both:
        raise GridError(f"{both[0]} is both --set and --grid: the grid sets it per point")
    return tuple(validated_axis(a, config_path, overrides) for a in axes)


def point_configs(
    axes: Sequence[Axis], config_path: str | None, overrides: Sequence[str]
) -> dict[Point, Config]:
    """Every grid point (the product of the axes, the first axis varying slowest; one
    empty point without axes) and its validated config (GridError naming the point when
    its values clash, e.g. serve_speed_min above serve_speed_max)."""
    configs = {}
    for point in itertools.product(*(a.settings for a in axes)):
        try:
            configs[point] = _load(config_path, overrides, point)
        except ConfigError as exc:
            shown = " ".join(s.override for s in point)
            raise GridError(f"grid point {shown}: {exc}") from None
    return configs


def expand(
    points: Sequence[Point], agents: Sequence[str], seeds: Sequence[int], serves: int
) -> tuple[Run, ...]:
    """The runs: every point x agent x seed, seeds varying fastest, indexed from 0."""
    combos = itertools.product(points, agents, seeds)
    return tuple(
        Run(i, point, agent, seed, serves) for i, (point, agent, seed) in enumerate(combos)
    )


def plan_sweep(
    grid: Sequence[str],
    agents: str,
    seeds: str,
    serves: int,
    config_path: str | None = None,
    overrides: Sequence[str] = (),
) -> Plan:
    """The sweep the options describe, every grid point's config validated; GridError
    naming the option at fault."""
    if serves < 1:
        raise GridError(f"--serves {serves}: at least one serve per run")
    axes = parse_axes(grid, config_path, overrides)
    names = parse_agents(agents, known_agents())
    configs = point_configs(axes, config_path, overrides)
    if AIF_AGENT in names and any(cfg.intero.save_counts for cfg in configs.values()):
        raise GridError(
            "intero.save_counts is set: every aif run of the sweep would write the same "
            "file; unset it (the --compare variants never write counts)"
        )
    runs = expand(list(configs), names, parse_seeds(seeds), serves)
    return Plan(axes, runs, configs)


def point_plan(cfg: Config, agents: Sequence[str], seeds: Sequence[int], serves: int) -> Plan:
    """The sweep of one grid point, no key swept: ``agents`` x ``seeds`` under ``cfg`` as
    it is (``sim --compare``: its variants x its seed)."""
    return Plan((), expand([()], agents, seeds, serves), {(): cfg})


# --- one run ----------------------------------------------------------------------------------


def play(cfg: Config, agent: str, serves: int, seed: int) -> dict[str, Any]:
    """simulate()'s result for one run, as ``aifpong sim`` plays it: a ``--compare``
    variant by :func:`aifpong.match.run_variant`, a plain agent by :func:`simulate`."""
    if agent in VARIANTS:
        return run_variant(cfg, agent, serves, seed)
    return simulate(cfg, agent, serves, seed)


def execute(
    cfg: Config, agent: str, serves: int, seed: int, die_once: str | None = None
) -> dict[str, Any]:
    """The Ray task: :func:`play`, unless ``die_once`` names a marker file this attempt is
    the first to create, when the worker process ends at once (fault injection: a
    crash Ray's retry must recover from)."""
    if die_once:
        _die_if_first(die_once)
    return play(cfg, agent, serves, seed)


def _die_if_first(marker: str) -> None:
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.write(fd, f"{os.getpid()}\n".encode())
    os.close(fd)
    os._exit(1)


def needs_vision(cfg: Config, agent: str) -> bool:
    """Whether the run brings the camera and level 2 (and so the weak vision models)."""
    if agent in VARIANTS:
        return VARIANTS[agent][1] == "fovea"
    return agent == AIF_AGENT and cfg.proprio.evidence == "fovea"


# --- rows and the summary ---------------------------------------------------------------------


def flatten(mapping: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts as one level of ``parent.child`` keys (lists kept as they are)."""
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def row_of(run: Run, result: Mapping[str, Any]) -> dict[str, Any]:
    """One run's row: ``run`` (its index), each grid key with its value, ``variant`` (the
    name given to --agents), then every field of simulate()'s result (``agent`` being the
    player simulate ran: a baseline or aif), nested dicts flattened (``score.player``)."""
    row: dict[str, Any] = {"run": run.index}
    row.update((s.key, s.value) for s in run.point)
    row["variant"] = run.agent
    row.update(flatten(result))
    return row


@dataclasses.dataclass(frozen=True)
class Interval:
    """A sample's mean and its confidence interval: mean ± half."""

    n: int
    mean: float
    sd: float | None
    half: float | None

    def as_dict(self) -> dict[str, Any]:
        """n, mean, sd, half and the interval's ends low = mean - half, high = mean + half."""
        ends = (None, None) if self.half is None else (self.mean - self.half, self.mean + self.half)
        return {"n": self.n, "mean": self.mean, "sd": self.sd, "half": self.half} | dict(
            zip(("low", "high"), ends, strict=True)
        )


def t_interval(values: Sequence[float], confidence: float = CONFIDENCE) -> Interval:
    """The Student-t interval of the mean of n values: x̄ ± t_{(1+c)/2, n-1} s / sqrt(n),
    x̄ the mean, s the sample standard deviation (divisor n - 1), t the quantile of
    Student's t with n - 1 degrees of freedom at (1 + c) / 2. With n = 1 there is no
    interval (sd and half None)."""
    from scipy import stats

    n = len(values)
    if n == 0:
        raise ValueError("no values")
    mean = math.fsum(values) / n
    if n == 1:
        return Interval(1, mean, None, None)
    sd = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1))
    half = float(stats.t.ppf((1 + confidence) / 2, n - 1)) * sd / math.sqrt(n)
    return Interval(n, mean, sd, half)


@dataclasses.dataclass(frozen=True)
class Cell:
    """A grid point x agent, summarised over its seeds."""

    point: tuple[tuple[str, Any], ...]
    variant: str
    runs: int
    stats: dict[str, Interval]

    def as_dict(self) -> dict[str, Any]:
        return {
            "point": dict(self.point),
            "variant": self.variant,
            "runs": self.runs,
            **{name: interval.as_dict() for name, interval in self.stats.items()},
        }


def summarize(
    rows: Sequence[Mapping[str, Any]],
    keys: Sequence[str],
    metrics: Sequence[str] = tuple(METRICS),
    confidence: float = CONFIDENCE,
) -> list[Cell]:
    """One Cell per (grid point, variant) in the rows' order: how many runs, and per
    metric the :func:`t_interval` over the runs that report it (a metric no run of the
    cell reports, e.g. ball_rmse_m for a baseline, is left out)."""
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for row in rows:
        ident = json.dumps([[row[k] for k in keys], row["variant"]])
        groups.setdefault(ident, []).append(row)
    cells = []
    for members in groups.values():
        stats = {}
        for metric in metrics:
            values = [float(r[metric]) for r in members if r.get(metric) is not None]
            if values:
                stats[metric] = t_interval(values, confidence)
        point = tuple((k, members[0][k]) for k in keys)
        cells.append(Cell(point, members[0]["variant"], len(members), stats))
    return cells


def figure_series(
    cells: Sequence[Cell], key: str, metric: str = FIGURE_METRIC
) -> dict[str, list[tuple[Any, Interval]]]:
    """For the figure of one swept key: a line per variant and setting of the other keys
    (its label), each a list of (the key's value, the metric's interval)."""
    series: dict[str, list[tuple[Any, Interval]]] = {}
    for cell in cells:
        if metric not in cell.stats:
            continue
        others = [f"{k}={v}" for k, v in cell.point if k != key]
        label = ", ".join([cell.variant, *others])
        series.setdefault(label, []).append((dict(cell.point)[key], cell.stats[metric]))
    return series


# --- outputs ----------------------------------------------------------------------------------


def check_out(text: str | None) -> Path | None:
    """The rows' file, refused before the sweep when its kind or folder is wrong."""
    if text is None:
        return None
    path = Path(text)
    if path.suffix.lower() not in OUT_SUFFIXES:
        raise GridError(f"--out {text!r}: the rows go to a {' or '.join(OUT_SUFFIXES)} file")
    if not path.parent.is_dir():
        raise GridError(f"--out {text!r}: folder {path.parent} does not exist")
    return path


def check_figures(text: str | None, axes: Sequence[Axis]) -> Path | None:
    """The figures' folder (made when they are drawn), refused when nothing is swept or
    it is a file."""
    if text is None:
        return None
    if not axes:
        raise GridError("--figures draws one figure per --grid key: give at least one --grid")
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise GridError(f"--figures {text!r} is a file, not a folder")
    return path


def _cell_text(value: Any) -> str:
    """A CSV cell: lists and dicts as JSON, None as nothing."""
    if value is None:
        return ""
    if isinstance(value, list | dict):
        return json.dumps(value)
    return str(value)


def write_rows(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """The rows to a JSON-lines file (one object a line) or a CSV file (the union of the
    rows' fields as columns, in the order first seen)."""
    if path.suffix.lower() == ".csv":
        columns = list(dict.fromkeys(k for row in rows for k in row))
        with open(path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=columns)
            writer.writeheader()
            for row in rows:
                writer.writerow({k: _cell_text(row.get(k)) for k in columns})
        return
    with open(path, "w") as fh:
        for row in rows:
            fh.write(json.dumps(row) + "\n")


def _shown(metric: str, interval: Interval | None) -> str:
    """mean ± half in the metric's unit (rates in %, RMSE in cm)."""
    if interval is None:
        return "-"
    scale, unit, digits = {
        "hit_rate": (100, "%", 1),
        "gaze_on_ball_rate": (100, "%", 1),
        "ball_rmse_m": (100, " cm", 1),
    }.get(metric, (1, "", 2))
    text = f"{interval.mean * scale:.{digits}f}"
    if interval.half is not None:
        text += f" ± {interval.half * scale:.{digits}f}"
    return text + unit


def print_table(cells: Sequence[Cell], keys: Sequence[str], title: str) -> None:
    """The summary: a row per grid point x agent, mean ± half-width per metric."""
    from rich.console import Console
    from rich.table import Table

    shown = [m for m in METRICS if any(m in c.stats for c in cells)]
    table = Table(title=title)
    for column in (*keys, "agent", "runs"):
        table.add_column(column, overflow="fold")  # a long key wraps, never cut short
    for metric in shown:
        table.add_column(METRICS[metric], justify="right")
    for cell in cells:
        values = [str(v) for _, v in cell.point]
        table.add_row(
            *values,
            cell.variant,
            str(cell.runs),
            *(_shown(m, cell.stats.get(m)) for m in shown),
        )
    Console().print(table)


def draw_figures(cells: Sequence[Cell], keys: Sequence[str], folder: Path) -> list[Path]:
    """One PNG per swept key, DIR/<key>.png: the hit rate's mean and confidence interval
    against the key's values, a line per agent and setting of the other keys."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for key in keys:
        series = figure_series(cells, key)
        values = list(dict.fromkeys(v for line in series.values() for v, _ in line))
        numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
        fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
        for label, line in series.items():
            xs = [v if numeric else values.index(v) for v, _ in line]
            ys = [i.mean for _, i in line]
            errors = [i.half or 0.0 for _, i in line]
            ax.errorbar(xs, ys, yerr=errors, marker="o", capsize=3, label=label)
        if not numeric:
            ax.set_xticks(range(len(values)), [str(v) for v in values])
        ax.set(
            xlabel=key,
            ylabel=f"hit rate (mean, {CONFIDENCE:.0%} t-interval over seeds)",
            title=f"aifpong sweep: hit rate by {key}",
        )
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = folder / f"{key}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


# --- progress ---------------------------------------------------------------------------------


class Progress:
    """Finished runs on stderr: a rich bar on a terminal, a plain line per run otherwise,
    or nothing."""

    def __init__(self, mode: str | None, total: int, command: str = COMMAND) -> None:
        self.mode, self.total, self.done, self.command = mode, total, 0, command
        self._bar: Any = None
        self._task: Any = None

    def __enter__(self) -> Progress:
        if self.mode == "bar":
            from rich.console import Console
            from rich.progress import MofNCompleteColumn
            from rich.progress import Progress as Bar

            columns = (*Bar.get_default_columns(), MofNCompleteColumn())
            self._bar = Bar(*columns, console=Console(stderr=True), transient=True)
            self._bar.start()
            self._task = self._bar.add_task("runs", total=self.total)
        return self

    def finished(self, run: Run, result: Mapping[str, Any] | None, error: str | None) -> None:
        self.done += 1
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done)
        if self.mode == "lines" or (error and self.mode):
            print(f"{self.command}: {self._line(run, result, error)}", file=sys.stderr)

    def _line(self, run: Run, result: Mapping[str, Any] | None, error: str | None) -> str:
        head = f"{self.done}/{self.total} {run.describe()}"
        if error is not None or result is None:
            return f"{head}: FAILED: {error}"
        rate = result.get("hit_rate")
        shown = "-" if rate is None else f"{rate:.1%}"
        return f"{head}: hit rate {shown} ({result.get('wall_seconds', 0.0):.1f} s)"

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()


def progress_mode(flag: bool | None, tty: bool) -> str | None:
    """--progress (True), --no-progress (False) or neither (None) -> "bar" on a terminal,
    "lines" elsewhere, None for no progress."""
    if flag is False:
        return None
    return "bar" if tty else "lines"


# --- Ray --------------------------------------------------------------------------------------


def import_ray() -> Any:
    """The ray module; ImportError when the extra is not installed."""
    import ray

    return ray


@contextlib.contextmanager
def ray_session(
    ray: Any, address: str | None, workers: int | None, object_store_mb: int
) -> Iterator[str]:
    """Ray for the sweep, shut down after it: the cluster at ``address`` (its own
    resources), else a new local instance of ``workers`` CPUs (default: every core) and
    ``object_store_mb`` of object store, never another session's. Yields a description."""
    if address and address != "local":
        check_reachable(address)
        ray.init(address=address, logging_level=logging.WARNING)
        where = f"the Ray cluster at {address}"
    else:
        cpus = workers or os.cpu_count() or 1
        ray.init(
            address="local",
            num_cpus=cpus,
            include_dashboard=False,
            object_store_memory=object_store_mb * 2**20,
            logging_level=logging.WARNING,
        )
        where = f"a local Ray of {cpus} CPUs"
    try:
        yield f"{where} ({int(ray.cluster_resources().get('CPU', 0))} CPUs in all)"
    finally:
        ray.shutdown()


def _vision_ready(plan: Plan) -> None:
    """Train the vision model once here, before the workers would, when the fovea runs
    all share one (its hash covers the physics, opponent and vision sections); with
    several, each run trains its own and a warning says so."""
    from aifpong.vision import ensure_default_model
    from shared.vision.model import config_hash

    need = [
        plan.configs[r.point] for r in plan.runs if needs_vision(plan.configs[r.point], r.agent)
    ]
    hashes = {config_hash(cfg): cfg for cfg in need}
    if len(hashes) == 1:
        ensure_default_model(next(iter(hashes.values())))
    elif hashes:
        log.warning(
            "the grid changes what the vision model is trained under: %d models, each "
            "trained by the runs that need it (vision.model_path is one file)",
            len(hashes),
        )


def execute_all(
    ray: Any,
    plan: Plan,
    retries: int,
    window: int,
    on_done: Callable[[Run, dict[str, Any] | None, str | None], None],
    die_once: str | None = None,
) -> tuple[dict[int, dict[str, Any]], dict[int, str]]:
    """Every run of the plan as a Ray task of one CPU (retried up to ``retries`` times
    when its worker dies), at most ``window`` in flight; ({index: result}, {index: why it
    failed}). A run that raises is not retried: its error is reported."""
    task = ray.remote(num_cpus=1, max_retries=retries)(execute)
    cfg_refs = {point: ray.put(cfg) for point, cfg in plan.configs.items()}
    queue = collections.deque(plan.runs)
    pending: dict[Any, Run] = {}
    results: dict[int, dict[str, Any]] = {}
    failures: dict[int, str] = {}
    while queue or pending:
        while queue and len(pending) < window:
            run = queue.popleft()
            ref = task.remote(cfg_refs[run.point], run.agent, run.serves, run.seed, die_once)
            pending[ref] = run
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            run = pending.pop(ref)
            try:
                results[run.index] = ray.get(ref)
            except ray.exceptions.RayError as exc:
                failures[run.index] = _why(exc)
            on_done(run, results.get(run.index), failures.get(run.index))
    return results, failures


def _why(exc: BaseException) -> str:
    """What made a run fail, in one line: the run's own exception when it raised (a
    RayTaskError's cause), else Ray's error (e.g. its worker died once too often)."""
    cause = getattr(exc, "cause", None)
    shown = cause if isinstance(cause, BaseException) else exc
    lines = str(shown).strip().splitlines()
    return f"{type(shown).__name__}: {lines[0] if lines else ''}"


def execute_in_processes(
    plan: Plan,
    jobs: int,
    on_done: Callable[[Run, dict[str, Any] | None, str | None], None],
) -> tuple[dict[int, dict[str, Any]], dict[int, str]]:
    """Every run of the plan by :func:`play` in ``jobs`` local worker processes, without
    Ray and its retries; ({index: result}, {index: why it failed}), as
    :func:`execute_all`. The workers are spawned, not forked: the vision model may have
    been trained through EGL here, and a forked EGL context is not a child's to use."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    results: dict[int, dict[str, Any]] = {}
    failures: dict[int, str] = {}
    spawn = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=spawn) as pool:
        futures = {
            pool.submit(play, plan.configs[run.point], run.agent, run.serves, run.seed): run
            for run in plan.runs
        }
        for future in as_completed(futures):
            run = futures[future]
            try:
                results[run.index] = future.result()
            except Exception as exc:  # the run's own error, or its worker's death
                failures[run.index] = _why(exc)
            on_done(run, results.get(run.index), failures.get(run.index))
    return results, failures


@dataclasses.dataclass(frozen=True)
class Where:
    """Where a plan runs on Ray: the cluster at ``address`` (None: a new local Ray),
    ``workers`` runs at once (None: every CPU), the local Ray's object store, and the
    times a run whose worker died is run again."""

    address: str | None = None
    workers: int | None = None
    object_store_mb: int = LOCAL_OBJECT_STORE_MB
    retries: int = RETRIES


def run_plan_on_ray(
    ray: Any, plan: Plan, where: Where, mode: str | None, command: str = COMMAND
) -> tuple[dict[int, dict[str, Any]], dict[int, str]]:
    """Every run of the plan on Ray (:func:`execute_all`), the vision model trained first
    (:func:`_vision_ready`), progress in ``mode`` (:func:`progress_mode`) and where and
    how long on stderr, each line starting with ``command``; ({index: result}, {index:
    why it failed})."""
    _vision_ready(plan)
    start = time.perf_counter()
    # What Ray prints for its workers and itself (some of it on stdout) goes to stderr:
    # stdout carries the summary alone.
    with (
        contextlib.redirect_stdout(sys.stderr),
        ray_session(ray, where.address, where.workers, where.object_store_mb) as place,
    ):
        ready = time.perf_counter()
        print(f"{command}: {len(plan.runs)} runs on {place}", file=sys.stderr)
        with Progress(mode, len(plan.runs), command) as progress:
            window = where.workers or len(plan.runs)
            results, failures = execute_all(
                ray, plan, where.retries, window, progress.finished, os.environ.get(DIE_ONCE_ENV)
            )
        runs_s, ray_s = time.perf_counter() - ready, ready - start
    print(
        f"{command}: {len(results)} runs done in {runs_s:.1f} s (Ray ready in {ray_s:.1f} s)",
        file=sys.stderr,
    )
    return results, failures


def run_plan_locally(
    plan: Plan, jobs: int, mode: str | None, command: str = COMMAND
) -> tuple[dict[int, dict[str, Any]], dict[int, str]]:
    """Every run of the plan in ``jobs`` local worker processes
    (:func:`execute_in_processes`), the vision model trained first, progress in ``mode``;
    what :func:`run_plan_on_ray` returns."""
    _vision_ready(plan)
    with Progress(mode, len(plan.runs), command) as progress:
        return execute_in_processes(plan, jobs, progress.finished)


def check_reachable(address: str, timeout: float = 5.0) -> None:
    """Refuse (ConnectionError) a host:port address where nothing accepts a TCP
    connection, rather than leave Ray retrying it for minutes; other forms (auto,
    ray://...) are Ray's to resolve."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "/" in address:
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise ConnectionError(f"no Ray head answers at {address}: {exc}") from None


# --- command line -----------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `aifpong sweep` (--config and --set are the CLI's own)."""
    parser.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="SECTION.KEY=V1,V2,...",
        help="a swept config key and its values, each parsed as --set parses it (commas "
        "inside [lists] or quotes do not split); repeatable: the grid is the product",
    )
    parser.add_argument(
        "--agents",
        default=None,
        metavar="A,B",
        help="what plays each grid point: sim --compare variants (random, tracker, "
        "intercept, aif-oracle, aif-fovea, ...) or aif (the config's evidence); default: "
        "baseline.agent",
    )
    parser.add_argument(
        "--seeds", default="0", metavar="LIST", help="seeds, e.g. 0-3 or 0,2,5 (default 0)"
    )
    parser.add_argument("--serves", type=positive_integer, default=200, help="rallies per run")
    parser.add_argument(
        "--workers",
        type=positive_integer,
        default=None,
        metavar="N",
        help="runs at once (default: every core of the local Ray, every CPU of a cluster)",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="a Ray cluster's address (host:port of its head); default: RAY_ADDRESS if set, "
        "else a new local Ray",
    )
    parser.add_argument(
        "--retries",
        type=non_negative_integer,
        metavar="N",
        default=RETRIES,
        help=f"times Ray reruns a run whose worker died (default {RETRIES})",
    )
    parser.add_argument(
        "--object-store-mb",
        type=positive_integer,
        default=LOCAL_OBJECT_STORE_MB,
        metavar="MB",
        help=f"the local Ray's object store (default {LOCAL_OBJECT_STORE_MB})",
    )
    parser.add_argument("--out", metavar="FILE", help="one row per run: FILE.jsonl or FILE.csv")
    parser.add_argument("--figures", metavar="DIR", help="one figure per swept key: DIR/KEY.png")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.add_argument(
        "--dry-run", action="store_true", help="list the runs and stop (no Ray needed)"
    )
    parser.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="finished runs on stderr: a bar on a terminal, else a line each (default: on)",
    )


def _plan_of(args: argparse.Namespace) -> tuple[Plan, Path | None, Path | None]:
    config_path = getattr(args, "config", None)
    overrides = list(getattr(args, "overrides", None) or [])
    agents = args.agents or load_config(config_path, overrides).baseline.agent
    plan = plan_sweep(args.grid, agents, args.seeds, args.serves, config_path, overrides)
    return plan, check_out(args.out), check_figures(args.figures, plan.axes)


def run(args: argparse.Namespace) -> int:
    """`aifpong sweep`: plan, run on Ray, write the rows, print the summary; 2 on bad input
    or without Ray, 1 when a run failed."""
    try:
        plan, out, figures = _plan_of(args)
    except (GridError, ConfigError) as exc:
        print(f"aifpong sweep: {exc}", file=sys.stderr)
        return 2
    if args.dry_run:
        for r in plan.runs:
            print(r.describe())
        print(f"{len(plan.runs)} runs", file=sys.stderr)
        return 0
    try:
        ray = import_ray()
    except ImportError as exc:
        print(
            f"aifpong sweep needs Ray, which is not installed ({exc}); install it with "
            f"{INSTALL_HINT}",
            file=sys.stderr,
        )
        return 2
    try:
        rows, failures = _sweep(ray, plan, args)
    except ConnectionError as exc:
        print(f"aifpong sweep: {exc}", file=sys.stderr)
        return 1
    if out is not None:
        write_rows(out, rows)
    _report(plan, rows, figures, args)
    for index, why in sorted(failures.items()):
        print(f"aifpong sweep: run {plan.runs[index].describe()} failed: {why}", file=sys.stderr)
    return 1 if failures else 0


def _sweep(ray: Any, plan: Plan, args: argparse.Namespace) -> tuple[list[dict], dict[int, str]]:
    """Run the plan on Ray; the rows of the runs that finished, in run order, and the
    failures."""
    address = args.address or os.environ.get("RAY_ADDRESS") or None
    where = Where(address, args.workers, args.object_store_mb, args.retries)
    mode = progress_mode(args.progress, sys.stderr.isatty())
    results, failures = run_plan_on_ray(ray, plan, where, mode)
    rows = [row_of(r, results[r.index]) for r in plan.runs if r.index in results]
    return rows, failures


def _report(plan: Plan, rows: list[dict], figures: Path | None, args: argparse.Namespace) -> None:
    cells = summarize(rows, plan.keys)
    if figures is not None and cells:
        for path in draw_figures(cells, plan.keys, figures):
            print(f"aifpong sweep: figure {path}", file=sys.stderr)
    if args.json:
        summary = {"runs": len(plan.runs), "done": len(rows), "confidence": CONFIDENCE}
        print(json.dumps(summary | {"cells": [c.as_dict() for c in cells]}))
        return
    serves = plan.runs[0].serves if plan.runs else 0
    title = (
        f"aifpong sweep: {len(rows)} runs of {serves} serves, mean ± "
        f"{CONFIDENCE:.0%} t-interval over seeds"
    )
    print_table(cells, plan.keys, title)
