"""The swarm's secrets directory (gcs.swarm_dir), its bus credentials (certificate authority
and identities, gcs.links.zenoh.credentials) and the access-control document they go with."""

from __future__ import annotations

import json
import multiprocessing
import os
import stat
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from gcs.links.zenoh.config import BusConfig, to_zenoh_config, zenoh_config_document
from gcs.links.zenoh.credentials import bus_security, swarm_bus_security
from gcs.links.zenoh.keys import SwarmKeys
from gcs.links.zenoh.security import (
    OBSERVER,
    SERVICE,
    VIEWER,
    BusSecurity,
    access_control,
    agent_identity,
    check_identity,
)
from gcs.swarm_dir import default_swarm_dir, ensure_secret, read_secret, swarm_dir, write_secret


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_the_directory_is_made_private_and_found_again(tmp_path):
    d = swarm_dir("s1", tmp_path / "a" / "secrets")
    assert d.created and mode(d.path) == 0o700 and mode(tmp_path / "a") == 0o700
    again = swarm_dir("s1", tmp_path / "a" / "secrets")
    assert again.path == d.path and not again.created


def test_default_directory_is_per_swarm_under_the_state_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path))
    assert default_swarm_dir("blue") == tmp_path / "mavswarm" / "blue"
    d = swarm_dir("blue")
    assert d.path == (tmp_path / "mavswarm" / "blue").resolve() and d.created
    with pytest.raises(ValueError):
        default_swarm_dir("../etc")  # a swarm name is one key chunk


def test_a_directory_or_secret_open_to_others_is_refused(tmp_path):
    loose = tmp_path / "loose"
    loose.mkdir(mode=0o755)
    os.chmod(loose, 0o755)
    with pytest.raises(ValueError, match="chmod 700"):
        swarm_dir("s", loose)
    f = tmp_path / "notadir"
    f.write_text("x")
    with pytest.raises(ValueError, match="not a directory"):
        swarm_dir("s", f)
    secret = swarm_dir("s", tmp_path / "ok").file("k")
    write_secret(secret, b"abc")
    assert mode(secret) == 0o600 and read_secret(secret) == b"abc"
    os.chmod(secret, 0o644)
    with pytest.raises(ValueError, match="chmod 600"):
        read_secret(secret)
    with pytest.raises(ValueError, match="missing"):
        read_secret(secret.with_name("nothing"))


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_identities_are_issued_by_the_swarms_own_ca(tmp_path):
    sec, d = swarm_bus_security("s", tmp_path / "sw", VIEWER)
    bus = d.file("bus")
    assert {p.name for p in bus.iterdir()} == {"ca.pem", "ca.key", "viewer.pem"}
    assert all(mode(p) == 0o600 for p in bus.iterdir()) and mode(bus) == 0o700
    ca, own = _cert(sec.ca_pem), _cert(sec.identity_pem)
    assert own.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "viewer"
    own.verify_directly_issued_by(ca)
    assert b"PRIVATE KEY" in sec.identity_pem.read_bytes()  # key and certificate in one 0600 file
    # the same identity again: the same files; another: the same CA
    assert bus_security(d, VIEWER) == sec
    a7 = bus_security(d, agent_identity(7))
    _cert(a7.identity_pem).verify_directly_issued_by(ca)
    # another swarm's directory: another CA, which this one's identities do not verify against
    other, _ = swarm_bus_security("s", tmp_path / "other", VIEWER)
    with pytest.raises(InvalidSignature):
        own.verify_directly_issued_by(_cert(other.ca_pem))


def test_without_the_ca_key_only_existing_identities_load(tmp_path):
    sec, d = swarm_bus_security("s", tmp_path / "sw", OBSERVER)
    (d.file("bus", "ca.key")).unlink()
    assert bus_security(d, OBSERVER) == sec
    with pytest.raises(ValueError, match="no ca.key"):
        bus_security(d, VIEWER)


def _issue(args: tuple[str, str]) -> str:
    directory, identity = args
    sec = bus_security(swarm_dir("s", directory), identity)
    return sec.ca_pem.read_text()


def test_processes_starting_together_agree_on_one_ca(tmp_path):
    names = [SERVICE, VIEWER, OBSERVER] + [agent_identity(s) for s in range(1, 6)]
    with multiprocessing.get_context("spawn").Pool(4) as pool:
        cas = pool.map(_issue, [(str(tmp_path / "sw"), n) for n in names])
    assert len(set(cas)) == 1
    ca = x509.load_pem_x509_certificate(cas[0].encode())
    for n in names:
        _cert(tmp_path / "sw" / "bus" / f"{n}.pem").verify_directly_issued_by(ca)
    assert isinstance(ca.public_key(), ec.EllipticCurvePublicKey)


@pytest.mark.parametrize("name", ["agent-0", "agent-256", "agent-01", "Viewer", "root", "", "agent-"])
def test_unknown_identities_are_refused(name):
    with pytest.raises(ValueError, match="unknown bus identity"):
        check_identity(name)


def test_access_control_gives_each_identity_only_its_own_keys():
    acl = access_control(SwarmKeys("s"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subject_cn = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    granted: dict[str, set[tuple[str, str]]] = {}  # CN -> (message, key) allowed on ingress
    for pol in acl["policies"]:
        for sid in pol["subjects"]:
            for cn in subject_cn[sid]:
                for rid in pol["rules"]:
                    r = rules[rid]
                    if r["flows"] == ["ingress"]:
                        granted.setdefault(cn, set()).update((m, k) for m in r["messages"] for k in r["key_exprs"])
    puts = {cn: {k for m, k in g if m == "put"} for cn, g in granted.items()}
    assert puts["agent-2"] == {"mavswarm/s/agent/2/state", "mavswarm/s/agent/2/telemetry"}
    assert puts["agent-1"] == {"mavswarm/s/agent/1/state", "mavswarm/s/agent/1/telemetry",
                               "mavswarm/s/service/status"}
    assert puts.get("viewer", set()) == set() and puts.get("observer", set()) == set()
    assert puts["service"] == {"mavswarm/s/agent/*/state", "mavswarm/s/agent/*/telemetry", "mavswarm/s/service/status"}
    assert ("query", "mavswarm/s/cmd") in granted["viewer"]
    assert ("query", "mavswarm/s/cmd") not in granted["observer"] | granted["agent-3"]
    assert all(("declare_queryable", "mavswarm/s/cmd") not in granted[cn] for cn in ("viewer", "observer", "agent-2"))
    assert not any(m == "delete" for g in granted.values() for m, _ in g)
    assert ("liveliness_token", "mavswarm/s/alive/follower/2") in granted["agent-2"]
    assert ("liveliness_token", "mavswarm/s/alive/leader/1") not in granted["agent-2"]


def test_a_secured_bus_config_runs_over_tls_and_zenoh_takes_it(tmp_path):
    sec, _ = swarm_bus_security("s", tmp_path / "sw", SERVICE)
    cfg = BusConfig("s", listen=("tcp/127.0.0.1:7500",), connect=("tls/10.0.0.2:7447",), security=sec)
    assert cfg.listen == ("tls/127.0.0.1:7500",) and cfg.connect == ("tls/10.0.0.2:7447",)
    doc = zenoh_config_document(cfg)
    assert doc["transport"]["link"]["tls"]["enable_mtls"] is True
    assert doc["transport"]["link"]["tls"]["root_ca_certificate"] == str(sec.ca_pem)
    z = to_zenoh_config(cfg)
    assert json.loads(z.get_json("access_control/default_permission")) == "deny"
    with pytest.raises(ValueError, match="TLS"):
        BusConfig("s", listen=("udp/127.0.0.1:7500",), security=sec)
    with pytest.raises(ValueError):
        BusConfig("s", listen=("tcp/127.0.0.1:7500",), security="creds")
    with pytest.raises(ValueError):
        BusSecurity(VIEWER, tmp_path / "nope.pem", sec.identity_pem)
    open_cfg = BusConfig("s", listen=("tcp/127.0.0.1:7500",), connect_timeout_s=2.0)
    assert "transport" not in zenoh_config_document(open_cfg)
    assert zenoh_config_document(open_cfg)["connect"] == {"endpoints": [], "timeout_ms": 2000, "exit_on_failure": False}
    assert isinstance(to_zenoh_config(open_cfg), zenoh.Config)


def test_a_secret_beside_the_bus_credentials_is_made_once(tmp_path):
    d = swarm_dir("s", tmp_path / "sw")
    calls: list[int] = []

    def make() -> bytes:
        calls.append(1)
        return os.urandom(32)
    path, made = ensure_secret(d, "mavlink-signing.key", make)
    assert made and mode(path) == 0o600 and len(path.read_bytes()) == 32
    again, made_again = ensure_secret(d, "mavlink-signing.key", make)
    assert again == path and not made_again and len(calls) == 1
    swarm_bus_security("s", d.path, VIEWER)  # the bus credentials live beside it
    assert {p.name for p in d.path.iterdir()} >= {"mavlink-signing.key", "bus"}
    for bad in ("", "../x", ".hidden", "a/b"):
        with pytest.raises(ValueError):
            ensure_secret(d, bad, make)
