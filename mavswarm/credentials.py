"""``mavswarm credentials IDENTITY``: a bus identity for your own agent, viewer or logger.

Makes the identity in the swarm's secrets directory if it is missing (the swarm's CA too),
prints where its files are, and with ``--zenoh-config FILE`` writes a Zenoh configuration
(JSON5) that any Zenoh binding opens as is: mutual TLS with that identity and the swarm's
access control (docs/zenoh.md, "Joining with your own code").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gcs.links.zenoh.config import BusConfig, zenoh_config_document
from gcs.links.zenoh.credentials import swarm_bus_security
from gcs.links.zenoh.security import OBSERVER, SERVICE, VIEWER, check_identity

__all__ = ["run"]

_RIGHTS = {SERVICE: "every agent's keys, the service status, the command and status queryables",
           VIEWER: "subscribe, query the status, send commands",
           OBSERVER: "subscribe and query the status"}


def run(args: argparse.Namespace) -> int:
    identity = check_identity(args.identity)
    security, secrets = swarm_bus_security(args.swarm, args.bus_credentials, identity)
    rights = _RIGHTS.get(identity) or f"put on agent/{identity[6:]}/state and /telemetry, its liveliness token" + \
        (", and serve commands and the status (the leader's process)" if identity == "agent-1" else "")
    print(f"swarm {args.swarm}: secrets directory {secrets.path}{' (new)' if secrets.created else ''}")
    print(f"  {'CA certificate:':<28}{security.ca_pem}")
    print(f"  {f'{identity} key + certificate:':<28}{security.identity_pem}")
    print(f"  {f'{identity} may:':<28}{rights}")
    if args.zenoh_config:
        bus = BusConfig(swarm=args.swarm, connect=tuple(args.zenoh_connect) or ("tcp/127.0.0.1:7447",),
                        security=security)
        out = Path(args.zenoh_config)
        out.write_text(json.dumps(zenoh_config_document(bus), indent=1) + "\n")
        print(f"  {'Zenoh configuration:':<28}{out} (connects to {', '.join(bus.connect)})")
    return 0
