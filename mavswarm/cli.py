"""``mavswarm``: one console script, one subcommand per job (README.md, "The command line").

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
from collections.abc import Callable, Sequence
from typing import NoReturn

__all__ = ["main", "build_parser", "OneLineParser", "DEMO_SCENARIO", "DEMO_FOLLOWERS"]

DEMO_SCENARIO = "spiral"  # what `mavswarm demo` flies unless told: Example Two ...
DEMO_FOLLOWERS = 4  # ... with four followers in a V


class DefaultsFormatter(argparse.HelpFormatter):
    """Every option's default in ``--help``: appended as ``(default: X)`` unless its help
    already says what the default is (flags, and None defaults without a word, show none)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text or action.default in (None, False, [], argparse.SUPPRESS) \
                or not action.option_strings or isinstance(action.default, bool):
            return text
        return f"{text} (default: %(default)s)"


class OneLineParser(argparse.ArgumentParser):
    """An argument error is one line, the reason first; the usage is for ``--help``."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", DefaultsFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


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


def _fraction(text: str) -> float:
    v = _finite_float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a fraction in [0, 1] (0.2 = 20 %), got {text!r}")
    return v


def _delay_ms(text: str) -> float:
    v = _finite_float(text)
    if not 0.0 <= v <= 5000.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 5000] ms, got {text!r}")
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


def _add_link_faults(p: argparse.ArgumentParser, mavlink: bool = True, neighbour: bool = True) -> None:
    """Simulated link faults (docs/faults.md): every MAVLink link, both directions; the neighbour links."""
    g = p.add_argument_group("simulated link faults (docs/faults.md)")
    if mavlink:
        g.add_argument("--link-loss", type=_fraction, default=0.0, metavar="P",
                       help="lose each MAVLink datagram with probability P, both directions (0.2 = 20 %%)")
        g.add_argument("--link-delay-ms", type=_delay_ms, default=0.0, metavar="D",
                       help="delay each MAVLink datagram by D simulated ms")
        g.add_argument("--link-jitter-ms", type=_delay_ms, default=0.0, metavar="J",
                       help="... +- J ms (uniform; J <= D)")
    if neighbour:
        g.add_argument("--neighbour-loss", type=_fraction, default=0.0, metavar="P",
                       help="lose each neighbour state message (Zenoh) with probability P, per receiving agent")
        g.add_argument("--neighbour-delay-ms", type=_delay_ms, default=0.0, metavar="D",
                       help="delay each neighbour state message by D simulated ms")
        g.add_argument("--neighbour-jitter-ms", type=_delay_ms, default=0.0, metavar="J",
                       help="... +- J ms (uniform; J <= D)")
    g.add_argument("--fault-seed", type=_int_range(0, 2**31 - 1), default=0, metavar="N",
                   help="seed of the simulated losses and delays (default 0)")


def _add_signing(p: argparse.ArgumentParser, default: str | None) -> None:
    """``--signing-key FILE``; with ``default`` (what happens without it) also ``--no-signing``."""
    g = p.add_mutually_exclusive_group() if default else p
    g.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing: the passphrase file (mode 0600) whose SHA-256 is the key; "
                        + (default or "default: run open, unsigned"))
    if default:
        g.add_argument("--no-signing", action="store_true",
                       help="run open, unsigned (for clients without signing, such as MAVSDK)")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   help="logging level (default INFO)")


def _add_bus_auth(p: argparse.ArgumentParser) -> None:
    """The bus's credentials (docs/zenoh.md, "Authentication and access control")."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--bus-credentials", default=None, metavar="DIR",
                   help="the swarm's secrets directory (default: ~/.local/state/mavswarm/<swarm>, made with "
                        "mode 0700 on first use); its bus/ holds the swarm's certificate authority and identities")
    g.add_argument("--no-bus-auth", action="store_true",
                   help="run the Zenoh bus open (plain tcp/, no certificates, no access control), e.g. for "
                        "third-party tools; anyone who reaches its endpoints can then command and forge state")


def _add_vehicle_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bind", default="127.0.0.1", metavar="ADDR",
                   help="IPv4 address the vehicle sockets bind to (default 127.0.0.1; 0.0.0.0: all)")
    p.add_argument("--speedup", type=_positive_float, default=1.0,
                   help="simulated seconds per wall-clock second (default 1)")
    p.add_argument("--epoch", type=_finite_float, default=None,
                   help="wall-clock UNIX time of simulated t = 0, shared by a swarm (default: now)")
    p.add_argument("--out", type=_host_port, action="append", default=[], metavar="HOST:PORT",
                   help="also push all telemetry to this UDP endpoint (repeatable)")
    p.add_argument("--model", choices=["paper", "rigid-body"], default="paper",
                   help="dynamics model (default paper: eq. (1)-(4))")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a vehicle parameter at start (repeatable; names as in PARAM_VALUE)")
    _add_signing(p, None)
    _add_common(p)


def _add_vehicle(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("vehicle", help="run one SITL quadrotor that speaks MAVLink 2 over UDP",
                       description="Run one simulated quadrotor. It binds ADDR:(base+sysid) "
                       "and serves every MAVLink peer that sends it a packet.")
    p.add_argument("--sysid", type=_int_range(1, 250), required=True, help="MAVLink system id (1..250)")
    p.add_argument("--port", type=_int_range(1024, 65535), default=None,
                   help="UDP port to bind (default 14540 + sysid)")
    p.add_argument("--base-port", type=_int_range(1024, 65000), default=14540,
                   help="base of the default port formula (default 14540)")
    p.add_argument("--x", type=_finite_float, default=0.0, help="initial east position, m (ENU)")
    p.add_argument("--y", type=_finite_float, default=0.0, help="initial north position, m (ENU)")
    p.add_argument("--z", type=_finite_float, default=0.0, help="initial height, m (ENU, >= 0)")
    p.add_argument("--yaw-deg", type=_finite_float, default=0.0,
                   help="initial yaw, degrees, ENU (0 = facing east)")
    _add_vehicle_common(p)
    p.set_defaults(_run="mavswarm.vehicle:run")


def _add_vehicle_host(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("vehicle-host", help="run many SITL quadrotors in one process (what `mavswarm sitl` starts)",
                       description="Run several simulated quadrotors in one process, each its own MAVLink 2 "
                       "endpoint (system id, UDP port, peers, streams, parameters) exactly as `mavswarm "
                       "vehicle`, their physics batched and one clock for all of them.")
    p.add_argument("--vehicle", action="append", required=True, metavar="SYSID,PORT,X,Y,Z,YAW_DEG",
                   help="one vehicle: system id, UDP port, start position (ENU m) and yaw (deg); repeatable")
    _add_vehicle_common(p)
    p.set_defaults(_run="mavswarm.vehicle:run_host")


def _add_sitl(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sitl", help="start N vehicle processes and watch them",
                       description="Start N vehicle processes (system ids 1..N, ports base+sysid), "
                       "report each ready when its heartbeat is seen, stop all on Ctrl-C/SIGTERM.")
    p.add_argument("--vehicles", type=_int_range(1, 1 << 31), default=None,
                   help="number of vehicles, at most 250 (default: as many as the scenario has, else 3)")
    p.add_argument("--base-port", type=_int_range(1024, 65535), default=14540,
                   help="vehicle s binds base + s (default 14540; every port must be <= 65535)")
    p.add_argument("--speedup", type=_positive_float, default=1.0, help="simulation speed-up factor")
    p.add_argument("--scenario", default=None,
                   help="initial positions from a scenario name (line, spiral, ...) or TOML file")
    p.add_argument("--spacing", type=_positive_float, default=2.0,
                   help="grid spacing in m when no scenario gives positions (default 2)")
    p.add_argument("--model", choices=["paper", "rigid-body"], default="paper", help="dynamics model")
    p.add_argument("--out", type=_host_port, action="append", default=[], metavar="HOST:PORT",
                   help="every vehicle also pushes telemetry to this endpoint (repeatable)")
    p.add_argument("--bind", default="127.0.0.1", metavar="ADDR",
                   help="IPv4 address the vehicles bind to (default 127.0.0.1; 0.0.0.0: all)")
    p.add_argument("--vehicles-per-host", type=_int_range(1, 250), default=None, metavar="K",
                   help="vehicles simulated per host process (default: N spread over one host per CPU core; "
                        "1: one `mavswarm vehicle` process each)")
    p.add_argument("--ready-timeout", type=_positive_float, default=None, metavar="S",
                   help="seconds to wait for every vehicle's heartbeat (default 30 + 1.5 N)")
    _add_link_faults(p, neighbour=False)
    p.add_argument("--swarm", default="default", help="swarm name: whose secrets directory holds the key")
    _add_signing(p, "default: the swarm's key, generated on first use")
    _add_common(p)
    p.set_defaults(_run="mavswarm.sitl:run")


def _add_followers_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--followers", type=_int_range(1, 1 << 31), default=None, metavar="N",
                   help="replace the scenario's followers by N (at most 249: system ids 2..250) in --shape, "
                        "linked follower to follower, the graph at most about sqrt(N) edges deep "
                        "(docs/formations.md)")
    p.add_argument("--shape", choices=["v", "grid", "ring"], default="v",
                   help="the shape of the --followers formation (default v)")


def _add_follower_flags(p: argparse.ArgumentParser, live: bool = False) -> None:
    p.add_argument("--follower-formulation", choices=["lag-aware", "paper"], default="lag-aware",
                   help="P2/P3's prediction model: lag-aware (default) also models the onboard attitude "
                        "loop's lag; paper is the double integrator of eq. (6)")
    p.add_argument("--follower-qp", choices=["daqp", "osqp"], default="daqp",
                   help="the QP back-end of P2/P3 (default daqp)")
    p.add_argument("--no-avoidance", action="store_true",
                   help="drop the followers' minimum-separation constraints (the paper has none)"
                        + ("; live, nothing keeps the vehicles apart" if live else ""))


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="fly a scenario offline in lock-step and draw its figures",
                       description="Run the leader's P1 and the followers' P2/P3 with the vehicles' "
                       "onboard P4 in one deterministic process (no sockets). Writes run.csv, "
                       "metrics.json and figures/ (PNG, SVG or PDF) into --out.")
    p.add_argument("--scenario", default="line",
                   help="line (Example One), spiral (Example Two), swap (two followers trade slots), "
                        "or a scenario TOML file")
    p.add_argument("--info", choices=["full", "limited"], default="full",
                   help="full = Problem P2 (whole plans shared), limited = P3 (state + first input)")
    p.add_argument("--duration", type=_positive_float, default=None, metavar="S",
                   help="simulated seconds (default: the scenario's)")
    _add_followers_flags(p)
    p.add_argument("--model", choices=["paper", "rigid-body"], default="paper", help="dynamics model")
    p.add_argument("--leader-scheme", choices=["rti-daqp", "sqp-daqp", "rti-osqp", "sqp-osqp", "ipopt", "fatrop"],
                   default="rti-daqp", help="how P1 is solved (default rti-daqp: one Gauss-Newton QP per "
                   "sample, by daqp; the osqp ones solve the same QP by ADMM)")
    _add_follower_flags(p)
    p.add_argument("--follower-model", choices=["full", "ideal"], default="full",
                   help="full (default): each follower is the vehicle with its onboard attitude MPC; ideal: "
                        "the paper's idealised two-layer model, a double integrator driven by u_tr")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    _add_figure_flags(p, "--out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_link_faults(p)
    _add_common(p)
    p.set_defaults(_run="mavswarm.simulate:run")


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="solver and simulation speed figures (prints a table)",
                       description="Time P1 (every scheme), P2, P3 and P4 (every QP back-end) per solve, "
                       "followers per core, and mavswarm simulate of Example One. A benchmark: figures, not pass/fail.")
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
    _add_bus_auth(p)
    _add_common(p)
    p.set_defaults(_run="mavswarm.view:run")


def _add_service_flags(p: argparse.ArgumentParser, demo: bool = False) -> None:
    p.add_argument("--scenario", default=None if demo else "line",
                   help="line (Example One), spiral (Example Two), or a scenario TOML file"
                        + (f" (default: {DEMO_SCENARIO} with {DEMO_FOLLOWERS} followers)" if demo else ""))
    _add_followers_flags(p)
    p.add_argument("--info", choices=["full", "limited"], default="full",
                   help="full = Problem P2 (whole plans shared), limited = P3 (state + first input)")
    p.add_argument("--duration", type=_positive_float, default=None, metavar="S",
                   help="simulated seconds of the scenario run (default: the scenario's)")
    p.add_argument("--speedup", type=_positive_float, default=1.0,
                   help="the vehicles' simulation speed-up (demo: launches them so; formation: a hint)")
    p.add_argument("--base-port", type=_int_range(1024, 65535), default=14540,
                   help="vehicle s is on UDP base + s (default 14540; every port must be <= 65535)")
    p.add_argument("--swarm", default="default", help="Zenoh swarm name (key prefix mavswarm/<swarm>/)")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/192.168.1.20:7447 (repeatable)")
    _add_bus_auth(p)
    p.add_argument("--log-dir", default=None, metavar="DIR",
                   help="write run.csv, metrics.json, latency.csv, faults.json and vehicle-<s>.tlog here")
    p.add_argument("--land-at-end", action="store_true", help="land when the scenario ends (default: hold)")
    p.add_argument("--hold-on-exit", action="store_true",
                   help="on Ctrl-C/SIGTERM hold the vehicles instead of landing them")
    p.add_argument("--no-latency-compensation", action="store_true",
                   help="do not predict the sampled state forward to the step's time")
    _add_follower_flags(p, live=True)
    p.add_argument("--no-lockstep", action="store_true",
                   help="let the vehicles run on when a setpoint is late (default: they wait for it, "
                        "so live runs match `mavswarm simulate` at any --speedup, at the cost of real time)")
    p.add_argument("--streams", choices=("auto", "full", "lean"), default="auto",
                   help="telemetry asked of each vehicle once connected: full (its defaults: position and "
                        "attitude at 50 Hz, ~144 messages/s), lean (only what the service reads, position and "
                        "attitude every 60 ms at T = 0.3 s, ~45 messages/s) or auto (lean above 25 vehicles)")


def _add_formation(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("formation", help="run the formation service against running vehicles",
                       description="Connect to the scenario's vehicles (UDP base + sysid), arm, enter "
                       "OFFBOARD and fly the leader (P1) and followers (P2/P3) over MAVLink, agents "
                       "talking over Zenoh (default: listen on tcp/127.0.0.1:7447).")
    _add_service_flags(p)
    p.add_argument("--agent", default=None, metavar="SYSIDS",
                   help="run only these agents: a system id or a list like 2-50,60 (the leader's process also "
                        "serves viewer commands)")
    p.add_argument("--vehicle-host", action="append", default=[], metavar="FIRST-LAST=ADDR",
                   help="vehicles FIRST..LAST are on ADDR (IPv4), still at UDP base + sysid (repeatable)")
    p.add_argument("--swarm-file", default=None, metavar="FILE",
                   help='TOML [vehicles] table of SYSID = "HOST:PORT", read after --vehicle-host '
                        "(docs/across-machines.md)")
    p.add_argument("--wait-start", action="store_true",
                   help="do not start at once: wait for ARM/START commands from a viewer")
    p.add_argument("--followers-wait", type=float, default=10.0, metavar="S",
                   help="with --agent 1: wait up to S wall seconds for every follower's process before "
                        "starting, so the spread swarm starts together (default 10; 0: start at once)")
    _add_link_faults(p, mavlink=False)
    _add_signing(p, "default: the swarm's key, generated on first use")
    _add_common(p)
    p.set_defaults(_run="mavswarm.formation:run")


def _add_figure_flags(p: argparse.ArgumentParser, where: str) -> None:
    p.add_argument("--no-figures", action="store_true", help=f"skip the figures ({where}/figures/)")
    p.add_argument("--figure-format", choices=["png", "svg", "pdf"], default="png",
                   help="the figures' file format (PNG at 300 dpi; SVG and PDF are vector)")


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="vehicles + formation service (+ viewer) in one command",
                       description="Start the scenario's vehicles, the formation service and, unless "
                       "--headless, the browser viewer, then wait with the vehicles ready until Start "
                       "scenario is pressed in the page (--autostart: start at once). --headless flies "
                       "at once, prints the run's summary as `mavswarm simulate` does and exits. "
                       "Ctrl-C lands every vehicle and stops all.")
    _add_service_flags(p, demo=True)
    p.add_argument("--headless", action="store_true",
                   help="no viewer: fly at once, print the summary, write the figures (with --log-dir), exit")
    p.add_argument("--autostart", action="store_true",
                   help="with the viewer: start at once instead of waiting for Start scenario")
    p.add_argument("--port", type=_int_range(1024, 65535), default=8080, help="viewer HTTP port")
    _add_figure_flags(p, "--log-dir")
    _add_link_faults(p)
    _add_signing(p, "default: the swarm's key, generated on first use")
    _add_common(p)
    p.set_defaults(_run="mavswarm.demo:run")


def _add_metrics(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("metrics", help="rebuild metrics.json of a run directory from its run log",
                       description="Recompute metrics.json (docs/metrics.md) from run.csv (and latency.csv, "
                       "faults.json when present), e.g. after the service was killed before writing it.")
    p.add_argument("dir", metavar="DIR", help="the run directory (--log-dir or --out of the run)")
    p.add_argument("--scenario", default=None, help="the scenario's name for metrics.json (default: the file's "
                   "or the directory's)")
    p.add_argument("--info", choices=["full", "limited"], default=None,
                   help="the information pattern flown (default: as the old metrics.json says, else full)")
    _add_common(p)
    p.set_defaults(_run="mavswarm.metrics:run")


def _add_link_proxy(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("link-proxy", help="simulated MAVLink links: a UDP proxy in front of vehicles "
                       "(what sitl/demo start for --link-*)",
                       description="Forward UDP between each vehicle's public port and its private one, "
                       "losing and delaying datagrams as the schedule says (docs/faults.md).")
    p.add_argument("--link", action="append", required=True, metavar="SYSID,PUBLIC_PORT,VEHICLE_PORT",
                   help="one vehicle's link (repeatable)")
    p.add_argument("--schedule", required=True, metavar="JSON", help="loss, delay and windows (from the launcher)")
    p.add_argument("--bind", default="127.0.0.1", metavar="ADDR", help="where the public ports bind")
    p.add_argument("--epoch", type=_finite_float, default=None, help="the swarm's epoch (UNIX s)")
    p.add_argument("--speedup", type=_positive_float, default=1.0, help="the vehicles' speed-up (delays are sim ms)")
    p.add_argument("--control-port", type=_int_range(0, 65535), default=0, metavar="PORT",
                   help="loopback UDP port for 't0 SECONDS' (the scenario's t = 0 on the vehicles' clock)")
    _add_common(p)
    p.set_defaults(_run="mavswarm.link_proxy:run")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("mavswarm")
    except PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown (not installed)"


def _add_credentials(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("credentials", help="a bus identity for your own agent, viewer or logger",
                       description="Make (if missing) and print a bus identity of the swarm: the CA certificate "
                       "and the identity's key + certificate file, and optionally a Zenoh configuration that "
                       "uses them (docs/zenoh.md, \"Joining with your own code\").")
    p.add_argument("identity", help="viewer (may command), observer (reads only) or agent-<sysid>")
    p.add_argument("--swarm", default="default", help="swarm name, the key chunk after mavswarm/")
    p.add_argument("--bus-credentials", default=None, metavar="DIR",
                   help="the swarm's secrets directory (default: ~/.local/state/mavswarm/<swarm>)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint(s) for the printed configuration (default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="also write the Zenoh configuration (JSON5) for this identity to FILE")
    _add_common(p)
    p.set_defaults(_run="mavswarm.credentials:run")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="mavswarm",
        description="MAVLink SITL ground-control service for quadrotor swarms "
        "(leader-follower distributed MPC).")
    parser.add_argument("--version", action="version", version=f"mavswarm {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in (_add_vehicle, _add_vehicle_host, _add_sitl, _add_simulate, _add_bench, _add_view, _add_formation,
                _add_demo, _add_credentials, _add_metrics, _add_link_proxy):
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # said by the subcommand's parser, so the line names it
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        sub.choices[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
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
