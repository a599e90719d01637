"""Hostile MAVLink against one airborne ``mavswarm vehicle``: what it costs, what it changes.

Starts one vehicle (signed with a throw-away key unless ``--open``), takes it off to 2 m with
a signed pymavlink ground station, then over loopback UDP:

1. one 64 KB datagram of PARAM_REQUEST_LIST frames: the telemetry gap around it, the vehicle's
   CPU for it, the PARAM_VALUEs it answers;
2. ``--frames`` hostile frames (tests/fuzz.py: random, truncated, valid-CRC random ids,
   mutated setpoints, bad flags, fake signatures, oversized datagrams) from ``--senders``
   sockets at about ``--rate`` datagrams a second, the ground station listening meanwhile.

Printed: frames and datagrams sent, the vehicle's CPU (psutil, % of one core) during the
flood and its CPU per 10^4 frames, telemetry received as a share of its 50 Hz, the longest
telemetry gap (wall), the height's largest excursion, its counters' increments
(NAMED_VALUE_INT) and datagrams the kernel dropped (its socket buffer full).

    .venv/bin/python bench/fuzz_vehicle.py [--frames 1000000] [--rate 4000] [--open]
"""

from __future__ import annotations

import argparse
import math
import signal
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.fuzz import hostile_stream  # noqa: E402
from tests.procs import VehicleProc, connect, drain, key_file, mav, udp_drops, wait_msg  # noqa: E402
from vehicles.mavlink_out import COUNTERS  # noqa: E402

SYSID = 3
SPEEDUP = 1.0
NAN = float("nan")


class Listener:
    """The ground station: sends heartbeats, records LOCAL_POSITION_NED (wall, stamp, height)."""

    def __init__(self, conn) -> None:
        self.conn = conn
        self.wall: list[float] = []
        self.stamps: list[int] = []
        self.z: list[float] = []
        self.modes: set[int] = set()
        self.counters: dict[str, int] = {}
        self._hb = 0.0

    def run(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            if time.monotonic() >= self._hb:
                self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, 8, 0, 0, 4)
                self._hb = time.monotonic() + 0.2
            m = self.conn.recv_match(blocking=True, timeout=min(left, 0.02))
            if m is None or m.get_srcSystem() != SYSID:
                continue
            kind = m.get_type()
            if kind == "LOCAL_POSITION_NED":
                self.wall.append(time.monotonic())
                self.stamps.append(m.time_boot_ms)
                self.z.append(-m.z)
            elif kind == "HEARTBEAT":
                self.modes.add(m.custom_mode)
            elif kind == "NAMED_VALUE_INT":
                self.counters[m.name] = m.value

    def reset(self) -> None:
        self.wall.clear()
        self.stamps.clear()
        self.z.clear()

    def summary(self, z0: float) -> str:
        gap = float(np.max(np.diff(self.wall))) if len(self.wall) > 1 else math.inf
        span = (self.stamps[-1] - self.stamps[0]) / 20.0 + 1.0 if self.stamps else math.inf
        share = len(set(self.stamps)) / span
        dz = max(abs(z - z0) for z in self.z) if self.z else math.nan
        return (f"telemetry {100 * share:.1f} % of 50 Hz, longest gap {gap * 1e3:.0f} ms, "
                f"height within {dz * 100:.1f} cm")


def command(conn, cmd: int, *params: float):
    conn.mav.command_long_send(SYSID, 1, cmd, 0, *(list(params) + [0.0] * (7 - len(params))))
    return wait_msg(conn, "COMMAND_ACK", 30, lambda m: m.command == cmd)


def cpu_s(p: psutil.Process) -> float:
    t = p.cpu_times()
    return t.user + t.system


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000, help="hostile frames to send (default 10^6)")
    ap.add_argument("--rate", type=float, default=4000.0, help="datagrams a second, about (default 4000)")
    ap.add_argument("--senders", type=int, default=30, help="source sockets (default 30)")
    ap.add_argument("--open", action="store_true", help="an open vehicle (every parser is reached)")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # stop the vehicle on the way out, as on Ctrl-C
    # First, while no vehicle waits for its ground station's heartbeats (it would land on their loss).
    rng = np.random.default_rng(a.seed)
    stream = hostile_stream(rng, SYSID)
    print(f"generating {a.frames} hostile frames ...", flush=True)
    batch: list[bytes] = []
    n_frames = 0
    while n_frames < a.frames:
        d, k = next(stream)
        batch.append(d)
        n_frames += k
    with tempfile.TemporaryDirectory() as tmp:
        path, key = key_file(Path(tmp))
        extra = [] if a.open else ["--signing-key", str(path)]
        with VehicleProc(SYSID, speedup=SPEEDUP, log_level="WARNING", extra=extra) as v:
            gcs = connect(v.port, signing=None if a.open else key)
            v.wait_ready(gcs)
            assert command(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mav.MAV_RESULT_ACCEPTED
            assert command(gcs, mav.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7).result == mav.MAV_RESULT_ACCEPTED
            z0 = -wait_msg(gcs, "LOCAL_POSITION_NED", 60, lambda m: m.z < -1.9 and abs(m.vz) < 0.03).z
            drain(gcs)
            vp = psutil.Process(v.pid)
            watch = Listener(gcs)
            watch.run(2.0)
            before = dict(watch.counters)
            print(f"vehicle {'open' if a.open else 'signed'}, hovering at {z0:.2f} m, speed-up {SPEEDUP:g}; "
                  f"machine load {psutil.getloadavg()[0]:.2f}")

            # 1. The one-datagram stall of issue 10.
            frame = bytes(mav.MAVLink_param_request_list_message(SYSID, 1).pack(mav.MAVLink(None, 255, 42)))
            asker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            asker.bind(("127.0.0.1", 0))
            asker.setblocking(False)
            watch.reset()
            watch.run(0.5)
            c0 = cpu_s(vp)
            asker.sendto(frame * (65507 // len(frame)), ("127.0.0.1", v.port))
            watch.run(2.0)
            c1 = cpu_s(vp)
            values = 0
            rx = mav.MAVLink(None)
            while True:
                try:
                    values += sum(m.get_type() == "PARAM_VALUE" for m in rx.parse_buffer(asker.recv(65535)) or [])
                except BlockingIOError:
                    break
            asker.close()
            print(f"64 KB of PARAM_REQUEST_LIST ({65507 // len(frame)} frames): {values} PARAM_VALUE back, vehicle "
                  f"CPU {100 * (c1 - c0) / 2.5:.1f} % of a core over those 2.5 s; {watch.summary(z0)}")

            # 2. The flood.
            socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(a.senders)]
            burst = max(1, int(a.rate * 0.02))  # per 20 ms
            drops0 = udp_drops(v.port)
            watch.reset()
            t0, c0 = time.monotonic(), cpu_s(vp)
            try:
                for i in range(0, len(batch), burst):
                    for j, d in enumerate(batch[i:i + burst]):
                        socks[(i + j) % len(socks)].sendto(d, ("127.0.0.1", v.port))
                    due = t0 + (i + burst) / a.rate
                    watch.run(max(0.005, due - time.monotonic()))  # always listen (and send heartbeats)
            finally:
                for s in socks:
                    s.close()
            t1, c1 = time.monotonic(), cpu_s(vp)
            watch.run(2.0)
            alive = v.proc is not None and v.proc.poll() is None
            wall = t1 - t0
            mb = sum(map(len, batch)) / 1e6
            print(f"{n_frames} frames in {len(batch)} datagrams ({mb:.1f} MB) over {wall:.1f} s "
                  f"({len(batch) / wall:.0f} datagrams/s, {n_frames / wall:.0f} frames/s)")
            print(f"vehicle alive: {alive}; CPU {100 * (c1 - c0) / wall:.1f} % of a core during the flood, "
                  f"{1e3 * (c1 - c0) / n_frames * 1e4:.0f} ms per 10^4 frames; {watch.summary(z0)}; "
                  f"modes seen {sorted(watch.modes)}")
            after = watch.counters
            print("counter increments: " + ", ".join(f"{k} {after.get(k, 0) - before.get(k, 0)}"
                                                     for k in COUNTERS if k != "PEERS")
                  + f"; peers now {after.get('PEERS')}; kernel drops {udp_drops(v.port) - drops0}")
            gcs.close()
            rc = v.stop()
            print(f"vehicle exit code {rc}, traceback in its log: {'Traceback' in v.logs()}")
            for line in v.logs().splitlines():
                if "ailsafe" in line or "LAND" in line:
                    print("vehicle log:", line[:200])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
