"""User/password credentials of the bus, in the file format zenoh's usrpwd auth reads.

One format serves both ends: zenoh's ``dictionary_file``, one ``user:password`` entry per
line (blank lines skipped; no comments, since zenoh would refuse them). A router checks
every client against the whole file (bus.credentials_file); a client takes its own entry
(bus.user) from such a file, or its password from the AIFPONG_BUS_PASSWORD environment
variable, which wins: that is how `aifpong up --secure` hands each child its password
without writing it on a command line that `ps` shows.
"""

from __future__ import annotations

import logging
import os
import secrets
from collections.abc import Iterable
from pathlib import Path

from shared.config import ConfigError, repo_path

log = logging.getLogger("aifpong.credentials")

PASSWORD_ENV = "AIFPONG_BUS_PASSWORD"
# The read-only identity of configs/zenoh/router-secure.json5 (monitors, echo, hz).
MONITOR = "monitor"
KEY = "bus.credentials_file"


def read_credentials(path: Path) -> dict[str, str]:
    """user -> password from a credentials file; a ConfigError naming the key (and the line)
    when the file is missing or is not what zenoh would accept."""
    try:
        text = path.read_text()
        mode = path.stat().st_mode
    except OSError as exc:
        raise ConfigError(f"config key '{KEY}': cannot read {path}: {exc.strerror}") from None
    if mode & 0o077:
        # Not refused: mounted secrets are often 0444; but say it, as ssh would.
        log.warning("%s is readable by other users; chmod 600 it", path)
    found: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        user, colon, password = (part.strip() for part in line.partition(":"))
        if not colon or not user or not password:
            raise ConfigError(
                f"config key '{KEY}': {path} line {number} is not 'user:password' (both non-empty)"
            )
        found[user] = password
    if not found:
        raise ConfigError(f"config key '{KEY}': {path} holds no 'user:password' line")
    return found


def new_passwords(users: Iterable[str]) -> dict[str, str]:
    """A fresh random password (192 bits, URL-safe: never a ':') for each user."""
    return {user: secrets.token_urlsafe(24) for user in users}


def write_credentials(path: Path, passwords: dict[str, str]) -> Path:
    """Write a new credentials file readable by its owner only (0600 from the start, so
    there is no moment at which another user could read it); refuses to overwrite."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.writelines(f"{user}:{password}\n" for user, password in passwords.items())
    return path


def password_for(user: str, credentials_file: str) -> str:
    """The password of ``user``: AIFPONG_BUS_PASSWORD when set, else its entry in the
    credentials file; a ConfigError saying what to set when there is neither."""
    from_env = os.environ.get(PASSWORD_ENV)
    if from_env:
        return from_env
    if not credentials_file:
        raise ConfigError(
            f"config key 'bus.user' is {user!r} but there is no password: set {PASSWORD_ENV} "
            f"or '{KEY}' (a file of user:password lines)"
        )
    path = repo_path(credentials_file)
    password = read_credentials(path).get(user)
    if password is None:
        raise ConfigError(f"config key '{KEY}': {path} holds no password for user {user!r}")
    return password
