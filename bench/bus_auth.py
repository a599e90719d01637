"""What authentication costs on the bus: an open session pair (tcp/) against an
authenticated one (mutual TLS + access control), side by side on loopback.

For each: the time to open a session (with the access-control document of 255 agents), the
one-way delivery time of a neighbour state (P2, 307 bytes) from one session's put to the
other's callback (one process, one clock), paced like a swarm's traffic and in a burst, and
the rate of a burst (the publisher blocks rather than drops). A benchmark: it prints figures, it asserts nothing.

    .venv/bin/python bench/bus_auth.py [--messages 2000] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs.links.wire import encode_state_full
from gcs.links.zenoh.bus import ZenohBus, poll_until
from gcs.links.zenoh.config import BusConfig
from gcs.links.zenoh.credentials import swarm_bus_security
from gcs.links.zenoh.security import SERVICE, VIEWER
from sitl.ports import free_tcp_port


def run(label: str, secured: bool, n: int, secrets: Path) -> dict[str, float | str]:
    sec = (lambda who: swarm_bus_security("bench", secrets, who)[0]) if secured else (lambda who: None)
    port = free_tcp_port()
    t0 = time.perf_counter()
    a = ZenohBus(BusConfig.loopback("bench", port, security=sec(SERVICE))).open()
    open_s = time.perf_counter() - t0
    b = ZenohBus(BusConfig.loopback("bench", None, [port], security=sec(VIEWER))).open()
    got: list[float] = []
    done = threading.Event()
    key = a.keys.state(1)

    def on_sample(sample) -> None:
        got.append(time.perf_counter() - float(np.frombuffer(sample.payload.to_bytes()[19:27], "<f8")[0]))
        if len(got) >= n:
            done.set()
    b.session.declare_subscriber(key, on_sample)
    assert poll_until(lambda: bool(list(a.session.info.peers_zid())), 10.0)
    time.sleep(0.5)  # the subscriber's declaration reaches the publisher (a benchmark may wait)
    pub = a.session.declare_publisher(key, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
    plan = np.zeros((10, 3))

    def send(k: int) -> None:
        x = np.array([time.perf_counter(), 0, 0, 0, 0, 0])  # the send time rides in x_tr[0]
        pub.put(encode_state_full(1, k, 0.3 * k, x, plan))
    for k in range(n):  # paced: one message per millisecond
        send(k)
        time.sleep(0.001)
    done.wait(30)
    paced = sorted(got)
    got.clear()
    done.clear()
    t1 = time.perf_counter()
    for k in range(n, 2 * n):  # a burst
        send(k)
    done.wait(30)
    burst_s = time.perf_counter() - t1  # until the last one arrived
    a.close()
    b.close()
    return {"bus": label, "open_ms": 1e3 * open_s,
            "paced_median_us": 1e6 * statistics.median(paced), "paced_p99_us": 1e6 * paced[int(0.99 * len(paced))],
            "burst_msgs_per_s": n / burst_s, "received": float(len(paced))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--messages", type=int, default=2000)
    ap.add_argument("--json", default=None, metavar="FILE")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        secrets = Path(tmp) / "secrets"
        rows = [run(label, secured, args.messages, secrets)
                for label, secured in (("open (tcp)", False), ("authenticated (mTLS + ACL)", True),
                                       ("open (tcp), again", False), ("authenticated, again", True))]
    print(f"{'bus':28s} {'open ms':>8s} {'paced median us':>16s} {'paced p99 us':>13s} {'burst msg/s':>12s}")
    for r in rows:
        print(f"{r['bus']:28s} {r['open_ms']:8.1f} {r['paced_median_us']:16.0f} {r['paced_p99_us']:13.0f} "
              f"{r['burst_msgs_per_s']:12.0f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
