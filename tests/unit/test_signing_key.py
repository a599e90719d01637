"""The swarm's signing key file: made once with mode 0600 in the swarm's secrets directory
(gcs.swarm_dir), found again, and every bad key file a one-line error."""

from __future__ import annotations

import os
import stat

import pytest

from gcs.swarm_dir import swarm_dir, write_secret
from sitl import signing_key as sk
from vehicles.mavlink_signing import key_from_passphrase


@pytest.fixture(autouse=True)
def private_state(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    return tmp_path / "state" / "mavswarm"


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_swarm_key_is_generated_once_with_mode_0600_in_a_0700_directory(private_state):
    path, key, created = sk.swarm_signing_key("alpha")
    assert created and path == private_state / "alpha" / sk.SIGNING_KEY_FILE
    assert mode(path) == 0o600 and mode(path.parent) == 0o700
    again, key2, created2 = sk.swarm_signing_key("alpha")
    assert (again, key2.secret, created2) == (path, key.secret, False)
    passphrase = path.read_text().strip()
    assert key.secret == key_from_passphrase(passphrase) and len(passphrase) >= 32
    assert sk.swarm_signing_key("beta")[1].secret != key.secret  # one key per swarm


def test_the_key_sits_in_a_given_secrets_directory(tmp_path):
    d = tmp_path / "mine"
    path, _, created = sk.swarm_signing_key("alpha", d)
    assert created and path == d.resolve() / sk.SIGNING_KEY_FILE and mode(d) == 0o700


def test_resolve_signing_choices(private_state, tmp_path):
    off = sk.resolve_signing(no_signing=True, key_file=None, swarm="s", generate=True)
    assert off.key is None and "off" in off.note
    none_yet = sk.resolve_signing(no_signing=False, key_file=None, swarm="s", generate=False)
    assert none_yet.key is None and not (private_state / "s").exists()  # looking makes nothing
    made = sk.resolve_signing(no_signing=False, key_file=None, swarm="s", generate=True)
    assert made.key is not None and "new swarm key" in made.note and str(made.path) in made.note
    found = sk.resolve_signing(no_signing=False, key_file=None, swarm="s", generate=False)
    assert found.key == made.key and "new" not in found.note
    given = tmp_path / "my.key"
    write_secret(given, b"my-own-passphrase\n")
    assert sk.resolve_signing(no_signing=False, key_file=str(given), swarm="s", generate=True).key.secret == \
        key_from_passphrase("my-own-passphrase")
    with pytest.raises(ValueError, match="exclude"):
        sk.resolve_signing(no_signing=True, key_file=str(given), swarm="s", generate=True)


@pytest.mark.parametrize("content, perm, why", [
    (b"good-passphrase\n", 0o644, "chmod 600"),
    (b"\xff\xfe binary", 0o600, "ASCII"),
    (b"short\n", 0o600, "8..255"),
    (b"has a space\n", 0o600, "without spaces"),
    (b"line-one-ok\nline-two\n", 0o600, "one line"),
    (b"", 0o600, "one line"),
])
def test_bad_key_files_are_one_line_errors(tmp_path, content, perm, why):
    p = tmp_path / "k"
    p.write_bytes(content)
    p.chmod(perm)
    with pytest.raises(ValueError, match=why) as e:
        sk.load_signing_key(p)
    assert "\n" not in str(e.value) and str(p) in str(e.value)


def test_missing_file_and_open_directory(tmp_path):
    with pytest.raises(ValueError, match="missing"):
        sk.load_signing_key(tmp_path / "nope")
    d = swarm_dir("open", tmp_path / "open").path
    d.chmod(0o755)
    with pytest.raises(ValueError, match="chmod 700"):
        sk.swarm_signing_key("open", d)
