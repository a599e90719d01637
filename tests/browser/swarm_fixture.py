"""A small real swarm on Zenoh for viewer tests: a peer that publishes real Telemetry for N
vehicles (a leader flying a circle, followers in their slots) and serves real commands.

This is not a mock of the formation service: it uses the real ``ZenohBus``, real payloads,
real liveliness tokens and the real command queryable, and its handler accepts or refuses
like a service does (a refusal carries the reason). It records every command it received,
so a test checks on the service side what the browser sent. It also publishes a service
status (``ServiceStatus``: phase, info pattern, speed-up, scenario ``SCENARIO``, formation
with a follower-follower edge, follower 3 reading follower 2 as well as the leader) at
start, on every change and at 1 Hz, as the formation service does.

After LAND the vehicles touch down at once and, a second later, disarm and report
ON_GROUND, as the vehicles' autopilot does; the status keeps saying LANDING, and follower 3
reports NEIGHBOUR_STALE from LAND on (the formation service lags and keeps a follower's
failsafe like that: what the viewer must not show as current). A refusal names the command
first, as the service's do ("RESUME refused in phase IDLE (allowed in HELD)").

Run as a process (for the benchmark): ``python tests/browser/swarm_fixture.py --listen
tcp/127.0.0.1:7460 --vehicles 50 --rate-hz 20 [--fly]``.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from gcs.control.info import InfoPattern
from gcs.links.wire import Failsafe, Telemetry, WireMode
from gcs.links.wire.command import Command, CommandCode, ReplyStatus
from gcs.links.wire.status import ServicePhase, make_status
from gcs.links.zenoh.bus import ZenohBus
from gcs.links.zenoh.config import BusConfig
from gcs.links.zenoh.keys import Role

__all__ = ["SwarmFixture", "MAX_OFFSET_M", "SCENARIO", "SPEEDUP"]

MAX_OFFSET_M = 20.0
SCENARIO = "fixture-circle"
SPEEDUP = 1.5


def _edges(n: int) -> list[tuple[int, int]]:
    """Every follower reads the leader; follower 3 also reads follower 2."""
    return [(i, 1) for i in range(2, n + 1)] + ([(3, 2)] if n >= 3 else [])


def _slot(i: int) -> tuple[float, float, float]:
    """Default offset of follower sysid i (>= 2): a V behind the leader."""
    k = i - 1
    side = 1.0 if k % 2 else -1.0
    rank = (k + 1) // 2
    return (-1.5 * rank, side * 1.5 * rank, 0.0)


class SwarmFixture:
    """Publishes ``n`` vehicles' telemetry at ``rate_hz`` and answers commands."""

    def __init__(self, config: BusConfig, n: int = 3, rate_hz: float = 20.0) -> None:
        self.n, self.rate_hz = n, rate_hz
        self.bus = ZenohBus(config)
        self.offsets = {i: _slot(i) for i in range(2, n + 1)}
        self.received: list[Command] = []
        self.armed = False
        self.mode = WireMode.ON_GROUND
        self.alt_m = 0.0
        self.moving = False
        self.landed_at: float | None = None  # monotonic time of LAND
        self.phase = 0.0
        self.service_phase = ServicePhase.IDLE
        self.info = InfoPattern.FULL
        self._status_key: tuple | None = None
        self._status_wall_s = -math.inf
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> SwarmFixture:
        self.bus.open()
        self.ports = {i: self.bus.declare_agent(i, Role.LEADER if i == 1 else Role.FOLLOWER)
                      for i in range(1, self.n + 1)}
        self.bus.serve_commands(self._handle)
        self.bus.declare_presence(Role.SERVICE, 0)  # after the queryable (docs/zenoh.md)
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self.bus.close()

    def __enter__(self) -> SwarmFixture:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def commands(self, code: CommandCode | None = None) -> list[Command]:
        with self._lock:
            return [c for c in self.received if code is None or c.code is code]

    # ------------------------------------------------------------ the service side
    def _handle(self, cmd: Command) -> tuple[ReplyStatus, str]:
        with self._lock:
            self.received.append(cmd)
            c = cmd.code
            ok, refused = ReplyStatus.ACCEPTED, ReplyStatus.REFUSED
            if c is CommandCode.SET_INFO_PATTERN:
                self.info = cmd.info
                return ok, f"info pattern {cmd.info.name}"
            if c is CommandCode.ARM_ALL:
                self.armed = True
                self.service_phase = ServicePhase.IDLE  # past any landing
                return ok, f"{self.n} vehicles armed"
            if c is CommandCode.TAKEOFF:
                if not self.armed:
                    return refused, "cannot take off: vehicles are not armed"
                self.mode, self.alt_m = WireMode.TAKEOFF, cmd.altitude_m
                return ok, f"taking off to {cmd.altitude_m:g} m"
            if c is CommandCode.START:
                if not self.armed:
                    return refused, "cannot start: vehicles are not armed"
                self.mode, self.moving = WireMode.OFFBOARD, True
                self.alt_m = self.alt_m or 2.0
                return ok, "formation run started"
            if c is CommandCode.HOLD:
                self.mode, self.moving = WireMode.HOLD, False
                return ok, "holding"
            if c is CommandCode.RESUME:
                if self.mode is not WireMode.HOLD:
                    return refused, f"RESUME refused in phase {self.service_phase.name} (allowed in HELD)"
                self.mode, self.moving = WireMode.OFFBOARD, True
                return ok, "resumed"
            if c is CommandCode.LAND:
                self.mode, self.moving, self.alt_m = WireMode.LAND, False, 0.0
                self.landed_at = time.monotonic()
                return ok, "landing"
            if c is CommandCode.DISARM:
                if self.alt_m > 0.0:
                    return refused, "cannot disarm in the air: land first"
                self.armed, self.mode = False, WireMode.ON_GROUND
                self.service_phase = ServicePhase.IDLE  # past the landing
                return ok, "disarmed"
            if c is CommandCode.SET_OFFSET:
                if cmd.target_sysid not in self.offsets:
                    return refused, f"no follower with sysid {cmd.target_sysid}"
                if max(abs(v) for v in cmd.offset_enu_m) > MAX_OFFSET_M:
                    return refused, (f"offset {cmd.offset_enu_m} is out of range: each "
                                     f"component must be within {MAX_OFFSET_M:g} m")
                self.offsets[cmd.target_sysid] = cmd.offset_enu_m
                return ok, f"follower {cmd.target_sysid} offset set"
            if c is CommandCode.SET_SCENARIO:
                if cmd.scenario not in ("line", "spiral"):
                    return refused, f"unknown scenario {cmd.scenario!r}"
                return ok, f"scenario {cmd.scenario}"
            return ok, c.name.lower()

    # ------------------------------------------------------------ the vehicles
    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        t0 = time.monotonic()
        next_t = t0
        while not self._stop.is_set():
            t = time.monotonic() - t0
            with self._lock:
                if self.moving:
                    self.phase += 0.3 * period
                if self.landed_at is not None and time.monotonic() - self.landed_at > 1.0:
                    self.armed, self.mode, self.landed_at = False, WireMode.ON_GROUND, None
                msgs = self._telemetry(t)
                status = self._status_due(t)
            for m in msgs:
                self.ports[m.sysid].publish_telemetry(m)
            if status is not None:
                self.bus.publish_service_status(status)
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def _status_due(self, t_s: float):
        """The status to put now (a change, or 1 s since the last), else None. Lock held."""
        if self.mode is WireMode.LAND or (self.mode is WireMode.ON_GROUND and self.service_phase
                                          is ServicePhase.LANDING):
            ph = ServicePhase.LANDING  # the service's status lags the touch-down
        elif self.mode is WireMode.HOLD:
            ph = ServicePhase.HELD
        else:
            ph = ServicePhase.RUNNING if self.moving else \
                ServicePhase.ARMED if self.armed else ServicePhase.IDLE
        self.service_phase = ph
        key = (ph, self.info, tuple(sorted(self.offsets.items())))
        now = time.monotonic()
        if key == self._status_key and now - self._status_wall_s < 1.0:
            return None
        self._status_key, self._status_wall_s = key, now
        return make_status(ph, self.info, SPEEDUP, SCENARIO, 1, self.offsets, _edges(self.n), t_sim_s=t_s)

    def _telemetry(self, t_s: float) -> list[Telemetry]:
        ph = self.phase
        lead = (3.0 * math.cos(ph), 3.0 * math.sin(ph), self.alt_m)
        yaw = ph + math.pi / 2
        q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        w = 557.14 if self.armed else 0.0
        out = []
        for i in range(1, self.n + 1):
            off = (0.0, 0.0, 0.0) if i == 1 else self.offsets[i]
            target = tuple(a + b for a, b in zip(lead, off))
            wobble = 0.05 * math.sin(t_s + i)  # in the air only: on the ground z stays 0
            p = target if i == 1 else (target[0] + wobble, target[1] + wobble,
                                       target[2] + (wobble if self.alt_m > 0 else 0.0))
            err = math.dist(p, target)
            out.append(Telemetry(
                sysid=i, seq=0, t_sim_s=t_s, role=Role.LEADER if i == 1 else Role.FOLLOWER,
                mode=self.mode, armed=self.armed, p_enu_m=p, q_wxyz=q,
                failsafe=Failsafe.NEIGHBOUR_STALE if i == 3 and self.service_phase is ServicePhase.LANDING
                else Failsafe.NONE,
                v_enu_m_s=(0.0, 0.0, 0.0), rotor_rad_s=(w + 5 * i, w, max(0.0, w - 3), w + 1),
                solve_time_s=0.001 * i, error_m=err, target_enu_m=target))
        return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--listen", required=True)
    ap.add_argument("--swarm", default="default")
    ap.add_argument("--vehicles", type=int, default=3)
    ap.add_argument("--rate-hz", type=float, default=20.0)
    ap.add_argument("--fly", action="store_true", help="start armed and flying (as after ARM_ALL, START)")
    a = ap.parse_args()
    fx = SwarmFixture(BusConfig(swarm=a.swarm, listen=(a.listen,)), a.vehicles, a.rate_hz)
    if a.fly:
        fx.armed, fx.mode, fx.moving, fx.alt_m = True, WireMode.OFFBOARD, True, 2.0
    fx.start()
    print("ready", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        fx.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
