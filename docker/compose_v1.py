"""docker/compose.yaml for Debian's docker-compose (1.29, the Python one), on stdout.

That release validates against a schema older than two keys the file uses: the top-level
`name` (give `-p aifpong` instead) and the health checks' `start_interval` (Docker Engine
25 and later; an older engine would ignore it anyway: its first check comes one
`interval` after the start). Those two are dropped and nothing else; merge keys come out
resolved (so the `x-` blocks they came from are left out) and the `${VAR:-default}` words
as they are, for compose to interpolate.
Relative paths stay relative to docker/: run compose with `--project-directory docker`.

    python3 docker/compose_v1.py [docker/compose.yaml] > /tmp/compose.v1.yaml
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import yaml

COMPOSE = Path(__file__).resolve().parent / "compose.yaml"
TOP_LEVEL = ("name",)  # keys docker-compose 1.29 refuses at the top of the file
HEALTHCHECK = ("start_interval",)  # and in a service's healthcheck


def for_v1(spec: dict[str, Any]) -> dict[str, Any]:
    """A copy of the compose data without the keys 1.29 does not know."""
    out = {
        key: value
        for key, value in spec.items()
        if key not in TOP_LEVEL and not key.startswith("x-")  # x-: anchors, merged already
    }
    services = {}
    for name, service in spec["services"].items():
        service = dict(service)
        if "healthcheck" in service:
            check = service["healthcheck"]
            service["healthcheck"] = {k: v for k, v in check.items() if k not in HEALTHCHECK}
        services[name] = service
    out["services"] = services
    return out


class _Plain(yaml.SafeDumper):
    """No anchors or aliases in the output: every service spelled out."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


def main(argv: list[str]) -> int:
    path = Path(argv[0]) if argv else COMPOSE
    spec = yaml.safe_load(path.read_text())
    sys.stdout.write(yaml.dump(for_v1(spec), Dumper=_Plain, sort_keys=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
