#!/usr/bin/env bash
# Play a match: router, services and a live monitor in this terminal; Ctrl-C stops it all.
# Creates .venv and installs the project with its live web view (the `view` extra: `--view`
# serves the match in the browser) the first time, again only when pyproject.toml changes;
# every argument goes to `aifpong up` (e.g. --duration 30 --no-monitor, or --view).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

if [[ ! -x .venv/bin/python ]]; then
    python="$(command -v python3.11 || command -v python3)"
    "$python" -m venv .venv
fi
stamp=".venv/.installed-run-$(sha256sum pyproject.toml | cut -c1-16)"
if [[ ! -e "$stamp" && ! -e "${stamp/-run-/-test-}" ]]; then
    .venv/bin/python -m pip install --quiet --disable-pip-version-check -e '.[view]'
    rm -f .venv/.installed-run-*
    touch "$stamp"
fi
exec .venv/bin/aifpong up "$@"
