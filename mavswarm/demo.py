"""``mavswarm demo``: vehicles + formation service (+ the browser viewer when there is one).

Starts the scenario's vehicles with the launcher (one shared epoch and speed-up), the
formation service in this process with the embedded Zenoh default (a peer listening on a
free loopback TCP port), and, unless ``--headless``, the ``web`` viewer if that package is
installed. Ctrl-C / SIGTERM: the service lands the vehicles, then every vehicle process is
stopped by PID. ``--headless --duration S --log-dir DIR`` runs unattended and leaves
``run.csv``, ``metrics.json``, ``latency.csv``, ``vehicle-<s>.tlog`` and the vehicle logs.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import signal
import subprocess
import sys
from pathlib import Path

from mavswarm.formation import bus_from_args, config_from_args, run_service, scenario_from_args
from sitl.ports import free_tcp_port
from gcs.links.bus_config import BusConfig
from gcs.service import FormationService
from sitl.launcher import Swarm, SwarmConfig, SwarmInterrupted, default_ready_timeout_s

__all__ = ["run", "viewer_endpoint"]

log = logging.getLogger(__name__)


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


def _start_viewer(args: argparse.Namespace, endpoint: str) -> subprocess.Popen | None:
    if args.headless:
        return None
    if importlib.util.find_spec("web") is None or importlib.util.find_spec("web.app") is None:
        print("viewer not available (no web.app); flying headless", flush=True)
        return None
    cmd = [sys.executable, "-m", "mavswarm", "view", f"--port={args.port}",
           f"--zenoh-connect={endpoint}", f"--swarm={args.swarm}"]
    print(f"viewer on http://127.0.0.1:{args.port}", flush=True)
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, process_group=0)


def run(args: argparse.Namespace) -> int:
    scenario = scenario_from_args(args)
    zport = free_tcp_port()
    bus = bus_from_args(args, zport)
    log_dir = Path(args.log_dir) if args.log_dir else None
    config = config_from_args(args, scenario, bus, autostart=True, exit_when_done=args.headless)
    swarm = Swarm(SwarmConfig(starts=scenario.starts, base_port=args.base_port, speedup=args.speedup,
                              log_dir=log_dir, log_level="WARNING"))
    service = FormationService(config)
    stopping: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        stopping.append(signum)
        swarm.request_stop()
        service.request_stop()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    viewer = None
    try:
        swarm.start()
        print(f"demo: {scenario.name}, {len(scenario.starts)} vehicles, info {args.info}, speedup "
              f"{args.speedup}, zenoh listen {','.join(bus.listen)}, pids "
              f"{','.join(str(p) for p in swarm.pids.values())}", flush=True)
        try:
            swarm.wait_ready(default_ready_timeout_s(len(scenario.starts)))
        except SwarmInterrupted:
            return 0
        viewer = _start_viewer(args, viewer_endpoint(bus))
        code = run_service(service)
        if log_dir is not None:
            print(f"demo: wrote {log_dir}/run.csv, metrics.json, latency.csv, vehicle-*.tlog", flush=True)
        return code
    finally:
        if viewer is not None and viewer.poll() is None:
            viewer.terminate()
            try:
                viewer.wait(10)
            except subprocess.TimeoutExpired:
                viewer.kill()
                viewer.wait()
        swarm.stop()
        for s, h in old.items():
            signal.signal(s, h)
