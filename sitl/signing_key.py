"""The swarm's MAVLink signing key: one passphrase file in the swarm's secrets directory.

The directory and its rules (mode 0700, files 0600, made once under its lock, files open to
others refused) are :mod:`gcs.swarm_dir`'s; the key's file, ``mavlink-signing.key``, sits
there beside the bus credentials (``bus/``). It holds one line, a passphrase of printable
ASCII without spaces; the 32-byte key is its SHA-256, as MAVProxy (``signing key
PASSPHRASE``) derives it, so one file serves the vehicles, the formation service and a
ground station (docs/mavlink.md, "Signing"). Every problem is a ValueError whose text is one
line naming the file.
"""

from __future__ import annotations

import re
import secrets
from dataclasses import dataclass
from pathlib import Path

from gcs.swarm_dir import default_swarm_dir, ensure_secret, read_secret, swarm_dir
from vehicles.mavlink_signing import SigningKey, key_from_passphrase

__all__ = ["SIGNING_KEY_FILE", "new_passphrase", "load_signing_key", "swarm_signing_key", "SigningChoice",
           "resolve_signing"]

SIGNING_KEY_FILE = "mavlink-signing.key"
_PASSPHRASE_RE = re.compile(r"^[!-~]{8,255}$")  # printable ASCII, no spaces (MAVProxy takes one word)


def new_passphrase() -> str:
    """A fresh random passphrase: 256 bits, URL-safe base64 (43 characters)."""
    return secrets.token_urlsafe(32)


def load_signing_key(path: Path | str) -> SigningKey:
    """The MAVLink signing key of a passphrase file (``--signing-key FILE``)."""
    p = Path(path)
    try:
        raw = read_secret(p)
    except OSError as exc:
        raise ValueError(f"cannot read {p}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise ValueError(f"{p}: a signing key file holds one line of ASCII text (a passphrase)") from None
    lines = text.splitlines() or [""]
    passphrase = lines[0].strip()
    if not _PASSPHRASE_RE.match(passphrase) or any(line.strip() for line in lines[1:]):
        raise ValueError(f"{p}: a signing key file holds one line: a passphrase of 8..255 printable "
                         f"ASCII characters without spaces")
    return SigningKey(key_from_passphrase(passphrase))


def swarm_signing_key(swarm: str, secrets_dir: Path | str | None = None) -> tuple[Path, SigningKey, bool]:
    """The swarm's signing key file (in ``secrets_dir``, else the swarm's default directory),
    made if missing: (path, key, created)."""
    path, created = ensure_secret(swarm_dir(swarm, secrets_dir), SIGNING_KEY_FILE,
                                  lambda: (new_passphrase() + "\n").encode("ascii"))
    return path, load_signing_key(path), created


@dataclass(frozen=True)
class SigningChoice:
    """How a command signs: the key file (None: open), the key, and one line telling the user."""

    path: Path | None
    key: SigningKey | None
    note: str


def resolve_signing(*, no_signing: bool, key_file: str | None, swarm: str, generate: bool,
                    secrets_dir: Path | str | None = None) -> SigningChoice:
    """``--no-signing`` / ``--signing-key FILE`` / the default: the swarm's key in its secrets
    directory (``secrets_dir``, e.g. ``--bus-credentials``; made if ``generate``, else used
    only if it exists)."""
    if no_signing and key_file:
        raise ValueError("--no-signing and --signing-key exclude each other")
    if no_signing:
        return SigningChoice(None, None, "signing: off (--no-signing): anyone who can reach the vehicles' ports "
                                         "can command them")
    if key_file:
        path = Path(key_file)
        return SigningChoice(path, load_signing_key(path), f"signing: key {path}")
    if not generate:
        d = Path(secrets_dir).expanduser() if secrets_dir is not None else default_swarm_dir(swarm)
        if not (d / SIGNING_KEY_FILE).exists():
            return SigningChoice(None, None, f"signing: off (no swarm key {d / SIGNING_KEY_FILE}; give one with "
                                             f"--signing-key)")
    path, key, created = swarm_signing_key(swarm, secrets_dir)
    how = "new swarm key" if created else "swarm key"
    return SigningChoice(path, key, f"signing: {how} {path} (mode 0600; MAVProxy: signing key $(cat {path}))")

