"""`aifpong alive SERVICE...`: exit 0 when every named service holds its liveliness token.

A service's token (``<prefix>/alive/<service>``) lives exactly as long as its session with
the router, so asking the router for the tokens is a health check that needs no port of
the service's own: docker/compose.yaml runs this in each container, and scripts wait with
``--wait`` for a deployment to come up. Exit status: 0 all alive, 1 some absent (or no
router reached), 2 a name that is no service.
"""

from __future__ import annotations

import argparse
import sys
import time

from aifpong.options import check_service, connect_option, non_negative_number
from shared.bus import Bus, BusError, connected_bus
from shared.config import Config

RETRY_S = 0.5  # pause between two asks while --wait allows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`aifpong alive SERVICE... [--connect ENDPOINT] [--wait S]`."""
    parser.add_argument("services", nargs="+", metavar="SERVICE", help="services that must be up")
    connect_option(parser)
    parser.add_argument(
        "--wait",
        type=non_negative_number,
        default=0.0,
        metavar="S",
        help="ask again for up to S seconds until all are alive (default: ask once)",
    )


def absent(bus: Bus, wanted: list[str]) -> list[str]:
    """The wanted services without a token on the bus now."""
    present = set(bus.alive())
    return [name for name in wanted if name not in present]


def _ask_until(cfg: Config, args: argparse.Namespace, deadline: float) -> list[str]:
    """Absent services at the last ask before the deadline; a router that is not up yet
    counts as everything absent until then (BusError once the time is over)."""
    while True:
        try:
            with connected_bus(cfg.bus, "alive", connect=args.connect) as bus:
                while True:
                    missing = absent(bus, args.services)
                    if not missing or time.monotonic() + RETRY_S > deadline:
                        return missing
                    time.sleep(RETRY_S)
        except BusError:
            if time.monotonic() + RETRY_S > deadline:
                raise
            time.sleep(RETRY_S)


def run(args: argparse.Namespace) -> int:
    """Check the tokens (args.cfg validated by the CLI); say on stderr who is absent."""
    for name in args.services:
        check_service(name)
    missing = _ask_until(args.cfg, args, time.monotonic() + args.wait)
    if missing:
        print(f"aifpong: not alive: {', '.join(missing)}", file=sys.stderr)
        return 1
    return 0
