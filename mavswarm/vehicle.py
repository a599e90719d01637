"""``mavswarm vehicle`` and ``mavswarm vehicle-host``: flags in, a vehicle host served, exit code out.

Both run :class:`vehicles.host.VehicleHost` (``mavswarm vehicle`` is a host of one vehicle)
until SIGTERM/SIGINT, after printing one ``READY sysid=S port=P`` line per vehicle once every
socket is bound. Bad flags are a one-line error (exit 2, from ``mavswarm.cli``); a port that
cannot be bound is a one-line error naming the flag that moves it, exit 1, and nothing is
left running. ``--signing-key FILE`` makes every vehicle of the host require MAVLink 2
signing (docs/mavlink.md, "Signing").
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys

from sitl.ports import vehicle_port
from sitl.scenarios import check_start_position
from sitl.signing_key import load_signing_key
from vehicles.dynamics import DynamicsModel
from vehicles.host import HostConfig, HostedVehicle, VehicleHost

__all__ = ["run", "run_host", "serve"]

log = logging.getLogger(__name__)


def _config(args: argparse.Namespace, vehicles: tuple[HostedVehicle, ...]) -> HostConfig:
    signing = load_signing_key(args.signing_key) if args.signing_key else None
    return HostConfig(vehicles, bind=args.bind, speedup=args.speedup, epoch_unix_s=args.epoch,
                      outs=tuple(args.out), params=tuple(args.param), signing=signing)


def run(args: argparse.Namespace) -> int:
    """``mavswarm vehicle``: one vehicle on ``--bind``:(``--port`` or base + sysid)."""
    port = args.port if args.port is not None else vehicle_port(args.sysid, args.base_port)
    check_start_position(args.sysid, (args.x, args.y, args.z))  # ValueError -> one line, exit 2
    vehicle = HostedVehicle(args.sysid, port, (args.x, args.y, args.z), math.radians(args.yaw_deg),
                            DynamicsModel(args.model))
    return serve(_config(args, (vehicle,)), "mavswarm vehicle", "choose another --port, or --base-port")


def run_host(args: argparse.Namespace) -> int:
    """``mavswarm vehicle-host``: every ``--vehicle`` in one process."""
    model = DynamicsModel(args.model)
    vehicles = tuple(HostedVehicle.from_spec(v, model) for v in args.vehicle)
    for v in vehicles:
        check_start_position(v.sysid, v.p_enu_m)
    return serve(_config(args, vehicles), "mavswarm vehicle-host", "choose other ports in --vehicle")


def serve(config: HostConfig, prog: str = "mavswarm vehicle-host", fix: str = "") -> int:
    """Bind, say READY, serve until SIGTERM/SIGINT. A port that cannot be bound: one line on
    stderr, ``prog: error: <reason>; <fix>``, and exit code 1."""
    try:
        host = VehicleHost(config)
    except OSError as exc:
        sys.stderr.write(f"{prog}: error: {exc.strerror or exc}" + (f"; {fix}" if fix else "") + "\n")
        return 1
    previous = {s: signal.signal(s, lambda *_: host.request_stop()) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        for sysid, port in host.ports.items():
            sys.stdout.write(f"READY sysid={sysid} port={port}\n")
        sys.stdout.flush()
        return host.serve()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
