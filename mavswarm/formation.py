"""``mavswarm formation``: the formation service alone, against running vehicles.

Builds a :class:`gcs.service.ServiceConfig` from the flags and a scenario (the top package
may import ``sitl`` for scenarios; ``gcs`` may not), installs SIGINT/SIGTERM handlers that
make the service land (or hold) its vehicles and stop, and runs it.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
from pathlib import Path

from gcs.control.info import InfoPattern
from gcs.control.shapes import FormationShape
from gcs.faults import FaultPlan
from gcs.links.mavlink.link import LinkError
from gcs.links.zenoh.config import BusConfig
from gcs.links.zenoh.credentials import swarm_bus_security
from gcs.links.zenoh.security import SERVICE, BusSecurity, agent_identity
from gcs.service import FormationService, ServiceConfig
from mavswarm.simulate import follower_config_from_args
from sitl.addresses import LOOPBACK, load_swarm_file, parse_host_range, vehicle_addresses
from sitl.ports import vehicle_port
from sitl.scenario_faults import schedule_with_flags
from sitl.scenarios import Scenario, ScenarioName, resolve_scenario
from sitl.signing_key import SigningChoice, resolve_signing

__all__ = ["run", "agents_from_text", "scenario_from_args", "scenario_resolver", "bus_from_args",
           "bus_security_from_args", "config_from_args", "run_service", "fault_plan", "signing_from_args"]

log = logging.getLogger(__name__)


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    sc = resolve_scenario(args.scenario)
    if not getattr(args, "followers", None):
        return sc
    return sc.with_followers(args.followers, shape=FormationShape(getattr(args, "shape", "v")))


def scenario_resolver(args: argparse.Namespace):
    """SET_SCENARIO's lookup for the service: a built-in scenario's name, or the name of the one
    the service started with (a command never makes the service read another file), with the
    same ``--followers`` (so the swarm's agents match) and ``--duration`` if given (else the
    new scenario's own); raises ValueError for any other name."""
    followers, duration = getattr(args, "followers", None), getattr(args, "duration", None)
    shape = getattr(args, "shape", "v")
    started = args.scenario
    started_name = resolve_scenario(started).name
    builtin = [n.value for n in ScenarioName]

    def resolve(name: str) -> Scenario:
        if name not in builtin and name != started_name:
            raise ValueError(f"unknown scenario {name!r}: a command names a built-in scenario ({', '.join(builtin)}) "
                             f"or the one this service started with ({started_name})")
        sc = scenario_from_args(argparse.Namespace(scenario=started if name == started_name else name,
                                                   followers=followers, shape=shape))
        return dataclasses.replace(sc, duration_s=duration) if duration else sc
    return resolve


def bus_security_from_args(args: argparse.Namespace, identity: str) -> BusSecurity | None:
    """The session's credentials (None with ``--no-bus-auth``); prints where they are once,
    unless the directory was given and already there."""
    if getattr(args, "no_bus_auth", False):
        return None
    given = getattr(args, "bus_credentials", None)
    security, secrets = swarm_bus_security(args.swarm, given, identity)
    if given is None or secrets.created:
        print(f"bus credentials: {secrets.path} ({'new' if secrets.created else 'existing'}, mode 0700; "
              f"identity {identity}; --no-bus-auth runs open)", flush=True)
    return security


def bus_from_args(args: argparse.Namespace, default_listen_port: int | None, identity: str) -> BusConfig:
    listen = tuple(args.zenoh_listen) or \
        ((f"tcp/127.0.0.1:{default_listen_port}",) if default_listen_port is not None else ())
    return BusConfig(swarm=args.swarm, listen=listen, connect=tuple(args.zenoh_connect),
                     security=bus_security_from_args(args, identity))


def agents_from_text(text: str) -> tuple[int, ...]:
    """``--agent``: a system id, or a list of ids and ranges (``2-50,60``)."""
    out: list[int] = []
    for part in text.split(","):
        lo, dash, hi = part.strip().partition("-")
        try:
            first, last = int(lo), int(hi if dash else lo)
        except ValueError:
            raise ValueError(f"--agent {text!r}: expected system ids and ranges like 2-50,60") from None
        if not 1 <= first <= last <= 255:
            raise ValueError(f"--agent {text!r}: system ids must lie in 1..255, ranges first <= last")
        out += range(first, last + 1)
    return tuple(dict.fromkeys(out))


def fault_plan(args: argparse.Namespace, scenario: Scenario) -> FaultPlan:
    """The scenario's [[fault]] tables with the command line's simulated link faults."""
    return FaultPlan(scenario.faults.process, schedule_with_flags(args, scenario.faults.links))


def signing_from_args(args: argparse.Namespace, generate: bool) -> SigningChoice:
    """``--signing-key`` / ``--no-signing`` / the swarm's key in its secrets directory
    (``--bus-credentials DIR`` where the command has it; ``generate``: made if missing)."""
    return resolve_signing(no_signing=args.no_signing, key_file=args.signing_key, swarm=args.swarm,
                           generate=generate, secrets_dir=getattr(args, "bus_credentials", None))


def config_from_args(args: argparse.Namespace, scenario: Scenario, bus: BusConfig, **kw) -> ServiceConfig:
    agent_text = getattr(args, "agent", None)
    agents = None if agent_text is None else agents_from_text(str(agent_text))
    missing = [a for a in agents or () if a not in scenario.formation.agents]
    if missing:
        raise ValueError(f"--agent {agent_text}: {missing} not in scenario {scenario.name} "
                         f"(agents {list(scenario.formation.agents)})")
    swarm_file = getattr(args, "swarm_file", None)
    addresses = vehicle_addresses([s.sysid for s in scenario.starts], args.base_port,
                                  [parse_host_range(t) for t in getattr(args, "vehicle_host", [])],
                                  load_swarm_file(swarm_file) if swarm_file else None)
    ports = {s: a.port for s, a in addresses.items()}
    hosts = {s: a.host for s, a in addresses.items() if a.host != LOOPBACK}
    return ServiceConfig(
        reference=scenario.reference, formation=scenario.formation, ports=ports, hosts=hosts, bus=bus,
        info=InfoPattern(args.info), duration_s=args.duration or scenario.duration_s,
        scenario_name=scenario.name, agents=agents,
        log_dir=Path(args.log_dir) if args.log_dir else None,
        land_at_end=args.land_at_end, land_on_exit=not getattr(args, "hold_on_exit", False),
        compensate_latency=not getattr(args, "no_latency_compensation", False),
        lockstep=not getattr(args, "no_lockstep", False),
        streams=getattr(args, "streams", "auto"),
        followers_wait_s=getattr(args, "followers_wait", 10.0),
        follower=follower_config_from_args(args, scenario),
        speedup_hint=args.speedup,
        **{"scenario_resolver": scenario_resolver(args), "faults": fault_plan(args, scenario), **kw})



def run_service(service: FormationService) -> int:
    """Run with SIGINT/SIGTERM -> request_stop (land/hold, clean stop)."""
    old = {s: signal.signal(s, lambda *_: service.request_stop()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return service.run()
    except LinkError as e:  # e.g. no vehicle answered: one line, not a traceback
        print(f"mavswarm: error: {e}", file=sys.stderr, flush=True)
        return 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def run(args: argparse.Namespace) -> int:
    scenario = scenario_from_args(args)
    vehicle_port(max(v.sysid for v in scenario.starts), args.base_port)  # refused before anything is made
    agents = None if args.agent is None else agents_from_text(str(args.agent))
    # a process flying several agents puts on all their keys: the service's identity
    identity = SERVICE if agents is None or len(agents) > 1 else agent_identity(agents[0])
    bus = bus_from_args(args, 7447 if not args.zenoh_listen and not args.zenoh_connect else None, identity)
    signing = signing_from_args(args, generate=True)
    config = config_from_args(args, scenario, bus, autostart=not args.wait_start,
                              exit_when_done=not args.wait_start, signing=signing.key)
    print(f"formation service: scenario {scenario.name}, agents {list(config.hosted)}, zenoh "
          f"listen={list(bus.listen)} connect={list(bus.connect)}", flush=True)
    print(signing.note, flush=True)
    return run_service(FormationService(config))
