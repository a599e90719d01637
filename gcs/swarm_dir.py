"""A swarm's secrets directory: one per swarm, mode 0700, every file in it 0600.

It holds what the processes of one swarm share and nobody else may read: the Zenoh bus's
certificate authority and identities (``gcs.links.zenoh.credentials``, under ``bus/``) and
the MAVLink signing key. The command-line adapters find it (:func:`swarm_dir`) and hand the
paths on in typed configs; libraries never look for it themselves. Where it is, and how to
copy it to another machine: docs/zenoh.md, "Authentication and access control".
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import stat
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from gcs.links.zenoh.keys import SwarmKeys

__all__ = ["SwarmDir", "swarm_dir", "default_swarm_dir", "write_secret", "read_secret", "ensure_secret", "locked"]

DIR_MODE = 0o700
FILE_MODE = 0o600
_LOCK = ".lock"


@dataclass(frozen=True, slots=True)
class SwarmDir:
    """A swarm's secrets directory; ``created``: this call made it (it was not there)."""

    path: Path
    created: bool = False

    def file(self, *parts: str) -> Path:
        return self.path.joinpath(*parts)


def default_swarm_dir(swarm: str) -> Path:
    """``$XDG_STATE_HOME/mavswarm/<swarm>`` (``~/.local/state/mavswarm/<swarm>`` by default)."""
    SwarmKeys(swarm)  # one key chunk: also a safe directory name
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "mavswarm" / swarm


def _check_private(path: Path, what: str) -> None:
    st = path.stat()
    if st.st_uid != os.getuid():
        raise ValueError(f"{what} {path} belongs to another user (uid {st.st_uid})")
    if stat.S_IMODE(st.st_mode) & 0o077:
        fix = "700" if path.is_dir() else "600"
        raise ValueError(f"{what} {path} is open to others (mode {stat.S_IMODE(st.st_mode):04o}): "
                         f"chmod {fix} {path}")


def swarm_dir(swarm: str, given: Path | str | None = None) -> SwarmDir:
    """The swarm's secrets directory: ``given``, else :func:`default_swarm_dir`; made (mode
    0700, parents too) if missing. ValueError if it is not a private directory of this user."""
    path = Path(given).expanduser() if given is not None else default_swarm_dir(swarm)
    created = False
    if not path.exists():
        old = os.umask(0o077)
        try:
            path.mkdir(mode=DIR_MODE, parents=True, exist_ok=True)
        finally:
            os.umask(old)
        created = True
    if not path.is_dir():
        raise ValueError(f"swarm secrets {path} is not a directory")
    _check_private(path, "swarm secrets directory")
    return SwarmDir(path.resolve(), created)


@contextlib.contextmanager
def locked(directory: Path) -> Iterator[None]:
    """An exclusive lock on ``directory`` across processes (two processes of one swarm may
    start at once and both find a secret missing: one makes it, the other then reads it)."""
    fd = os.open(directory / _LOCK, os.O_RDWR | os.O_CREAT, FILE_MODE)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def write_secret(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` with mode 0600, atomically (a reader sees all or nothing)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.chmod(tmp, FILE_MODE)
    os.replace(tmp, path)


def read_secret(path: Path) -> bytes:
    """The bytes of ``path``; ValueError if it is missing or open to others."""
    if not path.is_file():
        raise ValueError(f"{path} is missing")
    _check_private(path, "secret")
    return path.read_bytes()


def ensure_secret(secrets: SwarmDir, name: str, make: Callable[[], bytes]) -> tuple[Path, bool]:
    """The secret file ``name`` in the swarm's directory, written from ``make()`` if missing
    (under the directory's lock); and whether this call made it. E.g. a MAVLink signing key:
    ``ensure_secret(d, "mavlink-signing.key", lambda: os.urandom(32))``."""
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"a secret's name is one plain file name, got {name!r}")
    path = secrets.file(name)
    with locked(secrets.path):
        made = not path.exists()
        if made:
            write_secret(path, make())
        read_secret(path)  # checks the mode
    return path, made
