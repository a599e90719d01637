"""``mavswarm``: one console script, one subcommand per job (DESIGN.md section 6).

This module owns the command-line contract: every flag is declared here, and each
subcommand's implementation is imported only when that subcommand runs, so ``--help`` is
fast and a room's heavy dependencies load only when needed. Each implementation is a
function ``run(args: argparse.Namespace) -> int`` (the exit code).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import sys
from typing import Callable, Sequence

__all__ = ["main", "build_parser"]


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v) or v <= 0.0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return v


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v


def _int_range(lo: int, hi: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be in {lo}..{hi}, got {v}")
        return v
    return parse


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    try:
        p = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"bad port in {text!r}") from None
    if not 1 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range in {text!r}")
    return host, p


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   help="logging level (default INFO)")


def _add_vehicle(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("vehicle", help="run one SITL quadrotor that speaks MAVLink 2 over UDP",
                       description="Run one simulated quadrotor. It binds 127.0.0.1:(base+sysid) "
                       "and serves every MAVLink peer that sends it a packet.")
    p.add_argument("--sysid", type=_int_range(1, 250), required=True, help="MAVLink system id (1..250)")
    p.add_argument("--port", type=_int_range(1024, 65535), default=None,
                   help="UDP port to bind on 127.0.0.1 (default 14540 + sysid)")
    p.add_argument("--base-port", type=_int_range(1024, 65000), default=14540,
                   help="base of the default port formula (default 14540)")
    p.add_argument("--speedup", type=_positive_float, default=1.0,
                   help="simulated seconds per wall-clock second (default 1)")
    p.add_argument("--epoch", type=_finite_float, default=None,
                   help="wall-clock UNIX time of simulated t = 0, shared by a swarm (default: now)")
    p.add_argument("--out", type=_host_port, action="append", default=[], metavar="HOST:PORT",
                   help="also push all telemetry to this UDP endpoint (repeatable)")
    p.add_argument("--model", choices=["paper", "rigid-body"], default="paper",
                   help="dynamics model (default paper: eq. (1)-(4))")
    p.add_argument("--x", type=_finite_float, default=0.0, help="initial east position, m (ENU)")
    p.add_argument("--y", type=_finite_float, default=0.0, help="initial north position, m (ENU)")
    p.add_argument("--z", type=_finite_float, default=0.0, help="initial height, m (ENU, >= 0)")
    p.add_argument("--yaw-deg", type=_finite_float, default=0.0,
                   help="initial yaw, degrees, ENU (0 = facing east)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a vehicle parameter at start (repeatable; names as in PARAM_VALUE)")
    _add_common(p)
    p.set_defaults(_run="vehicles.process:run")


def _add_sitl(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sitl", help="start N vehicle processes and watch them",
                       description="Start N vehicle processes (system ids 1..N, ports base+sysid), "
                       "report each ready when its heartbeat is seen, stop all on Ctrl-C/SIGTERM.")
    p.add_argument("--vehicles", type=_int_range(1, 250), default=None,
                   help="number of vehicles (default: as many as the scenario has, else 3)")
    p.add_argument("--base-port", type=_int_range(1024, 65000), default=14540,
                   help="vehicle s binds base + s (default 14540)")
    p.add_argument("--speedup", type=_positive_float, default=1.0, help="simulation speed-up factor")
    p.add_argument("--scenario", default=None,
                   help="initial positions from a scenario name (line, spiral, ...) or TOML file")
    p.add_argument("--spacing", type=_positive_float, default=2.0,
                   help="grid spacing in m when no scenario gives positions (default 2)")
    p.add_argument("--model", choices=["paper", "rigid-body"], default="paper", help="dynamics model")
    p.add_argument("--out", type=_host_port, action="append", default=[], metavar="HOST:PORT",
                   help="every vehicle also pushes telemetry to this endpoint (repeatable)")
    p.add_argument("--ready-timeout", type=_positive_float, default=None, metavar="S",
                   help="seconds to wait for every vehicle's heartbeat (default 30 + 1.5 N)")
    _add_common(p)
    p.set_defaults(_run="sitl.launcher:run")


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="fly a scenario offline in lock-step and draw its figures",
                       description="Run the leader's P1 and the followers' P2/P3 with the vehicles' "
                       "onboard P4 in one deterministic process (no sockets). Writes run.csv, "
                       "metrics.json and figures/*.png into --out.")
    p.add_argument("--scenario", default="line",
                   help="line (Example One), spiral (Example Two), or a scenario TOML file")
    p.add_argument("--info", choices=["full", "limited"], default="full",
                   help="full = Problem P2 (whole plans shared), limited = P3 (state + first input)")
    p.add_argument("--duration", type=_positive_float, default=None, metavar="S",
                   help="simulated seconds (default: the scenario's)")
    p.add_argument("--followers", type=_int_range(1, 100), default=None, metavar="N",
                   help="replace the scenario's followers by N in a V with follower-follower edges")
    p.add_argument("--model", choices=["paper", "rigid-body"], default="paper", help="dynamics model")
    p.add_argument("--leader-scheme", choices=["rti-osqp", "sqp-osqp", "ipopt", "fatrop"],
                   default="rti-osqp", help="how P1 is solved (default rti-osqp)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_common(p)
    p.set_defaults(_run="sitl.simulate:run")


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="solver and simulation speed figures (prints a table)",
                       description="Time P1 (every scheme), P2, P3 and P4 per solve, followers per core, "
                       "and mavswarm simulate of Example One. A benchmark: figures, not pass/fail.")
    p.add_argument("--json", metavar="FILE", default=None, help="also write the figures as JSON")
    p.add_argument("--quick", action="store_true", help="shorter runs (9 s closed loops)")
    _add_common(p)
    p.set_defaults(_run="mavswarm.bench:run")


def _add_view(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="browser viewer and control panel of a swarm (Viser, from Zenoh)",
                       description="Serve a Viser page that shows a swarm from its Zenoh telemetry "
                       "and sends commands to its formation service. Prints the URL.")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; "
                   "default tcp/127.0.0.1:7447 when no --zenoh-listen is given)")
    p.add_argument("--zenoh-listen", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (optional)")
    p.add_argument("--swarm", default="default", help="swarm name, the key chunk after mavswarm/")
    p.add_argument("--port", type=_int_range(1, 65535), default=8080, help="HTTP port (default 8080)")
    p.add_argument("--host", default="127.0.0.1", help="HTTP bind address (default 127.0.0.1)")
    _add_common(p)
    p.set_defaults(_run="web.app:run")


def _add_service_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="line",
                   help="line (Example One), spiral (Example Two), or a scenario TOML file")
    p.add_argument("--followers", type=_int_range(1, 100), default=None, metavar="N",
                   help="replace the scenario's followers by N in a V with follower-follower edges")
    p.add_argument("--info", choices=["full", "limited"], default="full",
                   help="full = Problem P2 (whole plans shared), limited = P3 (state + first input)")
    p.add_argument("--duration", type=_positive_float, default=None, metavar="S",
                   help="simulated seconds of the scenario run (default: the scenario's)")
    p.add_argument("--speedup", type=_positive_float, default=1.0,
                   help="the vehicles' simulation speed-up (demo: launches them so; formation: a hint)")
    p.add_argument("--base-port", type=_int_range(1024, 65000), default=14540,
                   help="vehicle s is on UDP base + s (default 14540)")
    p.add_argument("--swarm", default="default", help="Zenoh swarm name (key prefix mavswarm/<swarm>/)")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/192.168.1.20:7447 (repeatable)")
    p.add_argument("--log-dir", default=None, metavar="DIR",
                   help="write run.csv, metrics.json, latency.csv and vehicle-<s>.tlog here")
    p.add_argument("--land-at-end", action="store_true", help="land when the scenario ends (default: hold)")
    p.add_argument("--hold-on-exit", action="store_true",
                   help="on Ctrl-C/SIGTERM hold the vehicles instead of landing them")
    p.add_argument("--no-latency-compensation", action="store_true",
                   help="do not predict the sampled state forward to the step's time")
    p.add_argument("--no-lockstep", action="store_true",
                   help="let the vehicles run on when a setpoint is late (default: they wait for it, "
                        "so live runs match `mavswarm simulate` at any --speedup, at the cost of real time)")


def _add_formation(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("formation", help="run the formation service against running vehicles",
                       description="Connect to the scenario's vehicles (UDP base + sysid), arm, enter "
                       "OFFBOARD and fly the leader (P1) and followers (P2/P3) over MAVLink, agents "
                       "talking over Zenoh (default: listen on tcp/127.0.0.1:7447).")
    _add_service_flags(p)
    p.add_argument("--agent", type=_int_range(1, 255), default=None, metavar="SYSID",
                   help="run only this agent (the leader's process also serves viewer commands)")
    p.add_argument("--wait-start", action="store_true",
                   help="do not start at once: wait for ARM/START commands from a viewer")
    p.add_argument("--followers-wait", type=float, default=10.0, metavar="S",
                   help="with --agent 1: wait up to S wall seconds for every follower's process before "
                        "starting, so the spread swarm starts together (default 10; 0: start at once)")
    _add_common(p)
    p.set_defaults(_run="mavswarm.formation:run")


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="vehicles + formation service (+ viewer) in one command",
                       description="Start the scenario's vehicles, the formation service and, unless "
                       "--headless, the browser viewer if available; Ctrl-C lands and stops all.")
    _add_service_flags(p)
    p.add_argument("--headless", action="store_true", help="no viewer; exit when the scenario ends")
    p.add_argument("--port", type=_int_range(1024, 65535), default=8080, help="viewer HTTP port (default 8080)")
    _add_common(p)
    p.set_defaults(_run="mavswarm.demo:run")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mavswarm",
        description="MAVLink SITL ground-control service for quadrotor swarms "
        "(leader-follower distributed MPC).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in (_add_vehicle, _add_sitl, _add_simulate, _add_bench, _add_view, _add_formation, _add_demo):
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=getattr(args, "log_level", "INFO"),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    module_name, func_name = args._run.split(":")
    run = getattr(importlib.import_module(module_name), func_name)
    try:
        return int(run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except ValueError as exc:  # bad input that only the implementation can check
        print(f"mavswarm {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
