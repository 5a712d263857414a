#!/usr/bin/env bash
# A base image for docker/Dockerfile made from Debian's packages alone, for a host that
# cannot pull python:3.11-slim: a minimal bookworm (Python 3.11 and its venv module) by
# debootstrap, imported as an image. Root only (debootstrap), with debootstrap installed.
#   docker/base.sh [TAG]          (default aifpong-base:bookworm)
#   docker build --build-arg BASE=aifpong-base:bookworm -f docker/Dockerfile -t aifpong .
# Environment: MIRROR (default http://deb.debian.org/debian), DOCKER (the client).
set -euo pipefail

tag="${1:-aifpong-base:bookworm}"
mirror="${MIRROR:-http://deb.debian.org/debian}"
docker="${DOCKER:-docker}"
# python3-venv brings ensurepip (pip and setuptools wheels) for the image's /opt/venv; the
# Mesa libraries are the Dockerfile's own step, as on any other base.
include="python3,python3-venv"

if [[ $(id -u) -ne 0 ]]; then
    echo "base.sh: debootstrap needs root" >&2
    exit 1
fi
root="$(mktemp -d "${TMPDIR:-/tmp}/aifpong-base.XXXXXX")"
trap 'rm -rf --one-file-system "$root"' EXIT

debootstrap --variant=minbase --include="$include" bookworm "$root" "$mirror" \
    >"$root.log" 2>&1 || {
    tail -n 30 "$root.log" >&2
    rm -f "$root.log"
    echo "base.sh: debootstrap from $mirror failed" >&2
    exit 1
}
rm -f "$root.log"
# What an image needs no copy of: downloaded packages, package lists (the Dockerfile runs
# apt-get update), logs.
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* "$root"/var/log/*
# An imported image has no environment: give it the one python:3.11-slim has (the
# Dockerfile's ENV PATH extends it).
tar --numeric-owner -C "$root" -c . | "$docker" import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'CMD ["python3"]' \
    --message "debootstrap --variant=minbase --include=$include bookworm $mirror" \
    - "$tag" >/dev/null
echo "base.sh: $tag made ($("$docker" image inspect -f '{{.Size}}' "$tag" | numfmt --to=iec))"
