"""Who may say what on a swarm's bus: identities, mutual TLS and Zenoh's access control.

Every session of an authenticated swarm holds one identity: a certificate whose common name
(CN) names it, signed by the swarm's own certificate authority (``credentials``). Both ends
of every link check the other's certificate against that authority (mutual TLS), and every
session filters what it receives by the sender's CN with the same access-control document,
so the rules hold in a peer-to-peer mesh whichever side opened a link. The identities and
their rights (docs/zenoh.md, "Authentication and access control"):

    service      the process that flies every agent: every agent's keys, the service status,
                 the command and status queryables
    agent-<s>    the process of agent s alone (``--agent s``): agent s's keys; agent-1, the
                 leader's process, also serves commands and the status
    viewer       subscribes, queries the status, sends commands (viewers and tools)
    observer     subscribes and queries the status only (loggers)

Everyone may subscribe to the swarm's keys and its liveliness tokens. Nobody may put on a
key that is not its own, declare a queryable that is not its own, or delete anything.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gcs.links.zenoh.keys import MAX_ID, SwarmKeys

__all__ = ["SERVICE", "VIEWER", "OBSERVER", "BusSecurity", "agent_identity", "check_identity", "identities",
           "access_control", "tls_settings"]

SERVICE, VIEWER, OBSERVER = "service", "viewer", "observer"
_AGENT_RE = re.compile(r"^agent-([1-9][0-9]{0,2})$")
_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                 "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]


def agent_identity(sysid: int) -> str:
    """The identity of the process that flies agent ``sysid`` alone."""
    if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= MAX_ID:
        raise ValueError(f"an agent's sysid is an integer in 1..{MAX_ID}, got {sysid!r}")
    return f"agent-{sysid}"


def check_identity(name: str) -> str:
    """``name`` if it is an identity (service, viewer, observer, agent-<1..255>); else ValueError."""
    if name in (SERVICE, VIEWER, OBSERVER):
        return name
    m = _AGENT_RE.match(name) if isinstance(name, str) else None
    if m is None or int(m.group(1)) > MAX_ID:
        raise ValueError(f"unknown bus identity {name!r}: expected service, viewer, observer or agent-<1..{MAX_ID}>")
    return name


def identities() -> list[str]:
    """Every identity, in the order the access-control document lists them."""
    return [SERVICE, VIEWER, OBSERVER] + [agent_identity(s) for s in range(1, MAX_ID + 1)]


@dataclass(frozen=True, slots=True)
class BusSecurity:
    """One session's credentials: the swarm's CA certificate and this identity's private key
    and certificate (one PEM file, mode 0600). Made by ``credentials.bus_security``."""

    identity: str
    ca_pem: Path
    identity_pem: Path

    def __post_init__(self) -> None:
        check_identity(self.identity)
        for name in ("ca_pem", "identity_pem"):
            p = Path(getattr(self, name))
            if not p.is_file():
                raise ValueError(f"bus credentials: {name} {p} is not a file")
            object.__setattr__(self, name, p)


def _rule(rule_id: str, messages: list[str], keys: list[str], flow: str = "ingress") -> dict[str, Any]:
    return {"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": keys}


def access_control(keys: SwarmKeys) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for a session of this swarm (default: deny)."""
    p = keys.prefix
    agent_keys = [f"{p}/agent/*/state", f"{p}/agent/*/telemetry"]
    rules = [
        _rule("member-read", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
              [f"{p}/**"]),
        _rule("member-status-query", ["query"], [keys.service_status]),
        _rule("member-egress", list(_ALL_MESSAGES), [f"{p}/**"], flow="egress"),
        _rule("service-put", ["put"], [keys.service_status]),
        _rule("service-queryables", ["declare_queryable", "reply"], [keys.cmd, keys.service_status]),
        _rule("service-token", ["liveliness_token"], [f"{p}/alive/service/0"]),
        _rule("all-agents-put", ["put"], agent_keys),
        _rule("all-agents-token", ["liveliness_token"], [f"{p}/alive/leader/1", f"{p}/alive/follower/*"]),
        _rule("viewer-command", ["query"], [keys.cmd]),
        _rule("viewer-token", ["liveliness_token"], [f"{p}/alive/viewer/*"]),
    ]
    service_rules = ["service-put", "service-queryables", "service-token"]
    subjects: list[dict[str, Any]] = [{"id": "members", "cert_common_names": identities()},
                                      {"id": SERVICE, "cert_common_names": [SERVICE]},
                                      {"id": VIEWER, "cert_common_names": [VIEWER]}]
    policies: list[dict[str, Any]] = [
        {"rules": ["member-read", "member-status-query", "member-egress"], "subjects": ["members"]},
        {"rules": [*service_rules, "all-agents-put", "all-agents-token"], "subjects": [SERVICE]},
        {"rules": ["viewer-command", "viewer-token"], "subjects": [VIEWER]},
    ]
    for s in range(1, MAX_ID + 1):
        name = agent_identity(s)
        token = f"{p}/alive/leader/1" if s == 1 else f"{p}/alive/follower/{s}"
        rules.append(_rule(f"{name}-put", ["put"], [keys.state(s), keys.telemetry(s)]))
        rules.append(_rule(f"{name}-token", ["liveliness_token"], [token]))
        subjects.append({"id": name, "cert_common_names": [name]})
        own = [f"{name}-put", f"{name}-token"] + (service_rules if s == 1 else [])
        policies.append({"rules": own, "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def tls_settings(sec: BusSecurity) -> dict[str, Any]:
    """Zenoh's ``transport.link.tls`` section: mutual TLS against the swarm's CA, both ways.
    Host names are not checked (peers meet by address, often 127.0.0.1): a peer is who its
    CA-signed certificate says, and the access-control rules follow that name."""
    pem = str(sec.identity_pem)
    return {"root_ca_certificate": str(sec.ca_pem), "enable_mtls": True, "verify_name_on_connect": False,
            "listen_private_key": pem, "listen_certificate": pem,
            "connect_private_key": pem, "connect_certificate": pem}
