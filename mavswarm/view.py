"""``mavswarm view``: the browser viewer's command-line adapter (flags in, exit code out).

Turns the parsed flags into a :class:`web.app.ViewerConfig`, serves until Ctrl-C or
SIGTERM, and stops the viewer. The ``web`` package itself takes only the typed config.
"""

from __future__ import annotations

import argparse
import signal
import threading

from gcs.links.zenoh.config import BusConfig
from gcs.links.zenoh.security import VIEWER
from mavswarm.formation import bus_security_from_args
from web.app import Viewer, ViewerConfig

__all__ = ["run", "bus_config_from_args", "viewer_config_from_args", "DEFAULT_CONNECT"]

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def bus_config_from_args(args: argparse.Namespace) -> BusConfig:
    """``--zenoh-connect`` (repeatable), ``--zenoh-listen``, ``--swarm``; with neither
    endpoint flag, connect to DEFAULT_CONNECT. The viewer's bus identity from
    ``--bus-credentials`` (or the swarm's default directory); ``--no-bus-auth``: open."""
    connect = tuple(args.zenoh_connect or ())
    listen = (args.zenoh_listen,) if args.zenoh_listen else ()
    if not connect and not listen:
        connect = (DEFAULT_CONNECT,)
    return BusConfig(swarm=args.swarm, listen=listen, connect=connect,
                     security=bus_security_from_args(args, VIEWER))


def viewer_config_from_args(args: argparse.Namespace) -> ViewerConfig:
    return ViewerConfig(bus_config_from_args(args), port=args.port, host=args.host)


def run(args: argparse.Namespace) -> int:
    """``mavswarm view``: serve until Ctrl-C or SIGTERM."""
    viewer = Viewer(viewer_config_from_args(args))
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    url = viewer.start()
    print(f"mavswarm view: open {url}", flush=True)
    try:
        while not done.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0
