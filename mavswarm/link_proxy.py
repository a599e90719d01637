"""``mavswarm link-proxy``: the command-line adapter of :mod:`sitl.linkproxy` (a readiness line
on stdout; serves until SIGTERM/SIGINT)."""

from __future__ import annotations

import logging
import signal
import sys
from typing import Any

from sitl.linkproxy import LinkProxy, ProxyLink, schedule_from_json

__all__ = ["run"]

log = logging.getLogger(__name__)


def run(args: Any) -> int:
    """``mavswarm link-proxy``: serve until SIGTERM/SIGINT."""
    links = [ProxyLink.from_spec(v) for v in args.link]
    try:
        proxy = LinkProxy(links, schedule_from_json(args.schedule), bind=args.bind, epoch_unix_s=args.epoch,
                          speedup=args.speedup, control_port=args.control_port)
    except OSError as exc:
        print(f"mavswarm link-proxy: error: cannot bind: {exc.strerror or exc}", file=sys.stderr, flush=True)
        return 1
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: proxy.stop())
    print(f"PROXY READY links={len(links)} control={proxy.control_port}", flush=True)
    try:
        proxy.serve()
    finally:
        log.info("forwarded %d, dropped %d datagrams", proxy.forwarded, proxy.dropped)
        proxy.close()
    return 0
