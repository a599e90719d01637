"""``mavswarm demo``: vehicles + formation service (+ the browser viewer when there is one).

Starts the scenario's vehicles with the launcher (one shared epoch and speed-up; a link
proxy in front of them with ``--link-*`` or a scenario's MAVLink loss windows), the
formation service in this process with the embedded Zenoh default (a peer listening on a
free loopback TCP port), and, unless ``--headless``, the ``web`` viewer, whose URL is
printed once it listens. With the viewer the service waits, vehicles connected, for Start
scenario (``--autostart``: at once); ``--headless`` flies at once, prints the run's summary
as ``mavswarm simulate`` does (and with ``--log-dir`` writes its figures), and exits.
The vehicles and the service sign their MAVLink with the swarm's key (generated on first use,
``--signing-key`` / ``--no-signing``). Ctrl-C / SIGTERM: the service lands the vehicles, then
every process is stopped by PID.

Beside the service a :class:`~sitl.faultrun.FaultRunner` watches the vehicle hosts (a
vehicle whose process exits is withdrawn, the others fly on) and carries out the scenario's
vehicle faults. ``--headless --duration S --log-dir DIR`` runs unattended and leaves
``run.csv``, ``metrics.json``, ``latency.csv``, ``faults.json``, ``vehicle-<s>.tlog`` and the
vehicle logs.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import logging
import re
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

from gcs.control.info import InfoPattern
from gcs.links.zenoh.config import BusConfig
from gcs.links.zenoh.security import SERVICE
from gcs.metrics import write_metrics
from gcs.runlog import read_run_log
from gcs.service import FormationService
from gcs.service.outcome import ExitCode
from gcs.service.record import rebuild_metrics
from gcs.swarm_dir import swarm_dir
from mavswarm.cli import DEMO_FOLLOWERS, DEMO_SCENARIO
from mavswarm.formation import bus_from_args, config_from_args, run_service, scenario_from_args, signing_from_args
from mavswarm.simulate import summary_lines
from sitl.faultrun import FaultRunner
from sitl.launcher import Swarm, SwarmConfig, SwarmError, SwarmInterrupted, default_ready_timeout_s
from sitl.monitor import VehicleMonitor
from sitl.ports import free_tcp_port, tcp_port_is_free, vehicle_port

__all__ = ["run", "viewer_endpoint"]

log = logging.getLogger(__name__)

AFTERMATH_WALL_S = 60.0  # after a [[fault]] killed the service: how long the vehicles' failsafes are watched
_URL = re.compile(r"open (http://\S+)")
_BANNER = ("╭", "│", "╰", "(viser)")  # Viser's own box around the URL: said once, by us


def viewer_endpoint(bus: BusConfig) -> str:
    """Where the viewer connects: the service's first listen endpoint, a wildcard host
    (``0.0.0.0``, ``[::]``) rewritten to loopback since the viewer runs on this machine."""
    if not bus.listen:
        raise ValueError("the demo's service listens on no Zenoh endpoint: the viewer could not reach it")
    proto, _, addr = bus.listen[0].partition("/")
    host, sep, port = addr.rpartition(":")
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"
    elif host in ("[::]", "::"):
        host = "[::1]"
    return f"{proto}/{host}{sep}{port}"


def _relay(proc: subprocess.Popen, waiting: bool) -> None:
    """The viewer's output: its URL once, as the demo's line, when it listens; the rest to stderr."""
    assert proc.stdout is not None
    for line in proc.stdout:
        if m := _URL.search(line):
            hint = "; press Start scenario there to fly" if waiting else ""
            print(f"demo: viewer on {m.group(1)}{hint}", flush=True)
        elif not line.lstrip().startswith(_BANNER):
            sys.stderr.write(line)


def _start_viewer(args: argparse.Namespace, endpoint: str, waiting: bool) -> subprocess.Popen | None:
    if args.headless:
        return None
    if importlib.util.find_spec("web") is None or importlib.util.find_spec("web.app") is None:
        print("viewer not available (no web.app); flying headless", flush=True)
        return None
    auth = "--no-bus-auth" if args.no_bus_auth else \
        f"--bus-credentials={swarm_dir(args.swarm, args.bus_credentials).path}"  # the service's directory
    cmd = [sys.executable, "-m", "mavswarm", "view", f"--port={args.port}",
           f"--zenoh-connect={endpoint}", f"--swarm={args.swarm}", auth, "--log-level=WARNING"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, process_group=0)
    threading.Thread(target=_relay, args=(proc, waiting), name="viewer-output", daemon=True).start()
    return proc


def _with_demo_defaults(args: argparse.Namespace) -> argparse.Namespace:
    """No --scenario: Example Two with DEMO_FOLLOWERS followers (unless --followers says)."""
    if args.scenario is not None:
        return args
    followers = args.followers if args.followers is not None else DEMO_FOLLOWERS
    return argparse.Namespace(**{**vars(args), "scenario": DEMO_SCENARIO, "followers": followers})


def _story(log_dir: Path, info: str, figures: bool, fmt: str) -> None:
    """The headless run's summary (as ``mavswarm simulate`` prints it) and its figures."""
    path = log_dir / "metrics.json"
    if not path.exists():
        print("demo: no control step was flown: no summary", flush=True)
        return
    metrics = json.loads(path.read_text())
    if metrics.get("leader") is None:
        print("demo: no leader in the log: no summary", flush=True)
        return
    for line in summary_lines(metrics, InfoPattern(info)):
        print(line, flush=True)
    if figures:
        from sitl.figures import draw_all

        draw_all(read_run_log(log_dir / "run.csv"), log_dir / "figures",
                 title=f"({metrics['scenario']}, {metrics['info']}, live)", fmt=fmt)


def run(args: argparse.Namespace) -> int:
    args = _with_demo_defaults(args)
    scenario = scenario_from_args(args)
    vehicle_port(max(v.sysid for v in scenario.starts), args.base_port)  # bad --base-port: refused first
    if not args.headless and not tcp_port_is_free(args.port):
        raise ValueError(f"viewer port {args.port} is in use on 127.0.0.1; choose another --port")
    zport = free_tcp_port()
    bus = bus_from_args(args, zport, SERVICE)
    scratch = tempfile.TemporaryDirectory(prefix="mavswarm-demo-") if args.headless and not args.log_dir else None
    log_dir = Path(args.log_dir) if args.log_dir else (Path(scratch.name) if scratch is not None else None)
    autostart = args.headless or args.autostart
    config = config_from_args(argparse.Namespace(**{**vars(args), "log_dir": log_dir}), scenario, bus,
                              autostart=autostart, exit_when_done=args.headless, kill_in_process=True)
    plan = config.faults
    # A passive witness of what the vehicles do on their own after a process fault (their failsafes).
    monitor = VehicleMonitor() if plan.process else None
    signing = signing_from_args(args, generate=True)  # a key only once the flags are good
    config = dataclasses.replace(config, signing=signing.key)
    swarm = Swarm(SwarmConfig(starts=scenario.starts, base_port=args.base_port, speedup=args.speedup,
                              log_dir=log_dir, log_level="WARNING", links=plan.links, solo=plan.solo_vehicles,
                              outs=(monitor.address,) if monitor is not None else (),
                              signing_key_file=signing.path))
    services: list[FormationService] = []  # built once the hosts run (metrics.json gets their CPU)
    runner: FaultRunner | None = None
    stopping: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        stopping.append(signum)
        swarm.request_stop()
        for service in services:
            service.request_stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    viewer = None
    try:
        print(signing.note, flush=True)
        try:
            swarm.start()
        except SwarmError as exc:  # a port in use: one line naming the flag
            print(f"mavswarm demo: error: {exc}", file=sys.stderr, flush=True)
            return 1
        print(f"demo: {scenario.name}, {len(scenario.starts)} vehicles, info {args.info}, speedup "
              f"{args.speedup}, zenoh listen {','.join(bus.listen)}, pids "
              f"{','.join(str(p) for p in swarm.host_pids)}"
              + (f", link proxy pid {swarm.proxy.pid}" if swarm.proxy is not None else ""), flush=True)
        try:
            swarm.wait_ready(default_ready_timeout_s(len(scenario.starts)))
        except SwarmInterrupted:
            return 0
        except SwarmError as exc:
            print(f"mavswarm demo: error: {exc}", file=sys.stderr, flush=True)
            return 1
        services.append(FormationService(dataclasses.replace(
            config, cpu_watch={"vehicle_host": tuple(swarm.host_pids)})))
        if stopping:
            return 0
        viewer = _start_viewer(args, viewer_endpoint(bus), waiting=not autostart)
        service = services[0]
        runner = FaultRunner(plan, swarm, service, args.speedup)
        runner.start()
        code = run_service(service)
        if code == ExitCode.SERVICE_KILLED and monitor is not None:
            _aftermath(monitor, service, log_dir, stopping)
        elif monitor is not None:
            _vehicle_effects(monitor, service, log_dir)
        if args.headless and code == 0 and log_dir is not None:
            _story(log_dir, service.state.info.value, figures=not args.no_figures and scratch is None,
                   fmt=args.figure_format)
        if args.log_dir:
            figs = "" if args.no_figures or not args.headless else ", figures/"
            print(f"demo: wrote {log_dir}/run.csv, metrics.json, latency.csv, faults.json, vehicle-*.tlog{figs}",
                  flush=True)
        print(f"demo: exit code {code}" + (f" ({ExitCode(code).name})" if code in set(ExitCode) else ""), flush=True)
        return code
    finally:
        if runner is not None:
            runner.stop()
        if viewer is not None and viewer.poll() is None:
            viewer.terminate()
            try:
                viewer.wait(10)
            except subprocess.TimeoutExpired:
                viewer.kill()
                viewer.wait()
        swarm.stop()
        if monitor is not None:
            monitor.close()
        for s, h in old.items():
            signal.signal(s, h)
        if scratch is not None:
            scratch.cleanup()


def _vehicle_effects(monitor: VehicleMonitor, service: FormationService, log_dir: Path | None) -> None:
    """After a run with process faults: what each fault's vehicles did on their own since (the
    monitor's record: HOLD, LAND, touch-down), added to the fault's effect in faults.json and
    metrics.json."""
    seen = monitor.all()
    for record in service.outcome.faults:
        for s, v in sorted(seen.items()):
            if record.about and s not in record.about:
                continue
            for t, what in v.changes:
                if record.at_sim_s is None or not t < record.at_sim_s:
                    record.effect.append(f"vehicle {s} at sim {t:.2f} s: {what}")
    if log_dir is None:
        return
    service.write_fault_log()
    path = log_dir / "metrics.json"
    try:
        metrics = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        log.error("metrics.json not updated with the faults' effects: %s", e)
        return
    metrics["faults"] = service.outcome.to_json()["faults"]
    write_metrics(path, metrics)


def _aftermath(monitor: VehicleMonitor, service: FormationService, log_dir: Path | None,
               stopping: list[int]) -> None:
    """The service is dead (a [[fault]]): watch the vehicles' own failsafes until every one is
    disarmed (bounded), record what they did as the fault's effect, rebuild metrics.json."""
    print("demo: the service was killed by a fault: watching the vehicles' failsafes", flush=True)
    monitor.wait(lambda seen: bool(stopping) or all(not v.armed for v in seen.values()), AFTERMATH_WALL_S)
    record = next((f for f in service.outcome.faults if " service " in f" {f.what} "), None)
    for s, v in monitor.all().items():
        for t, what in v.changes:
            if record is not None and (record.at_sim_s is None or t >= record.at_sim_s):
                record.effect.append(f"vehicle {s} at sim {t:.2f} s: {what}")
    if log_dir is not None:
        service.write_fault_log()
        try:
            rebuild_metrics(log_dir, extra={"exit_code": int(ExitCode.SERVICE_KILLED)})
        except (OSError, ValueError) as e:
            log.error("metrics.json not rebuilt: %s", e)
