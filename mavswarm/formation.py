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

from gcs.control.follower_mpc import InfoPattern
from gcs.links.bus_config import BusConfig
from gcs.links.mavlink_link import LinkError
from gcs.service import FormationService, ServiceConfig
from sitl.ports import vehicle_port
from sitl.scenarios import Scenario, resolve_scenario

__all__ = ["run", "scenario_from_args", "scenario_resolver", "bus_from_args", "config_from_args", "run_service"]

log = logging.getLogger(__name__)


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    sc = resolve_scenario(args.scenario)
    return sc.with_followers(args.followers) if getattr(args, "followers", None) else sc


def scenario_resolver(args: argparse.Namespace):
    """SET_SCENARIO's lookup for the service: a name as ``--scenario`` takes it, with the same
    ``--followers`` (so the swarm's agents match) and ``--duration`` if given (else the new
    scenario's own); raises ValueError for an unknown name."""
    followers, duration = getattr(args, "followers", None), getattr(args, "duration", None)

    def resolve(name: str) -> Scenario:
        sc = scenario_from_args(argparse.Namespace(scenario=name, followers=followers))
        return dataclasses.replace(sc, duration_s=duration) if duration else sc
    return resolve


def bus_from_args(args: argparse.Namespace, default_listen_port: int | None) -> BusConfig:
    listen = tuple(args.zenoh_listen) or \
        ((f"tcp/127.0.0.1:{default_listen_port}",) if default_listen_port is not None else ())
    return BusConfig(swarm=args.swarm, listen=listen, connect=tuple(args.zenoh_connect))


def config_from_args(args: argparse.Namespace, scenario: Scenario, bus: BusConfig, **kw) -> ServiceConfig:
    agents = None if getattr(args, "agent", None) is None else (args.agent,)
    if agents and args.agent not in scenario.formation.agents:
        raise ValueError(f"--agent {args.agent} is not in scenario {scenario.name} "
                         f"(agents {list(scenario.formation.agents)})")
    ports = {s.sysid: vehicle_port(s.sysid, args.base_port) for s in scenario.starts}
    return ServiceConfig(
        reference=scenario.reference, formation=scenario.formation, ports=ports, bus=bus,
        info=InfoPattern(args.info), duration_s=args.duration or scenario.duration_s,
        scenario_name=scenario.name, agents=agents,
        log_dir=Path(args.log_dir) if args.log_dir else None,
        land_at_end=args.land_at_end, land_on_exit=not getattr(args, "hold_on_exit", False),
        compensate_latency=not getattr(args, "no_latency_compensation", False),
        lockstep=not getattr(args, "no_lockstep", False),
        followers_wait_s=getattr(args, "followers_wait", 10.0),
        speedup_hint=args.speedup, **{"scenario_resolver": scenario_resolver(args), **kw})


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
    bus = bus_from_args(args, 7447 if not args.zenoh_listen and not args.zenoh_connect else None)
    config = config_from_args(args, scenario, bus, autostart=not args.wait_start,
                              exit_when_done=not args.wait_start)
    print(f"formation service: scenario {scenario.name}, agents {list(config.agents)}, zenoh "
          f"listen={list(bus.listen)} connect={list(bus.connect)}", flush=True)
    return run_service(FormationService(config))
