"""``mavswarm sitl``: the launcher's command-line adapter (flags in, readiness lines and an exit
code out; the crash policy in :mod:`sitl.launcher`)."""

from __future__ import annotations

import dataclasses
import os
import select
import signal
import sys

from sitl.launcher import (
    ExitCode,
    NotReadyError,
    PortInUseError,
    Swarm,
    SwarmConfig,
    SwarmInterrupted,
    VehicleExit,
    VehicleExitedError,
    default_ready_timeout_s,
)
from sitl.ports import MAX_SYSID
from sitl.scenario_faults import schedule_with_flags
from sitl.scenarios import resolve_starts
from sitl.signing_key import resolve_signing
from vehicles.dynamics import DynamicsModel

__all__ = ["run"]


def run(args) -> int:
    """``mavswarm sitl``: launch, report readiness, run until a signal or a vehicle exits."""
    if args.vehicles is not None and args.vehicles > MAX_SYSID:  # before building the starts
        raise ValueError(f"--vehicles {args.vehicles}: only system ids 1..{MAX_SYSID} are free for vehicles "
                         f"(251..255 are kept for ground stations)")
    starts = resolve_starts(args.scenario, args.vehicles, args.spacing)
    config = SwarmConfig(starts=starts, base_port=args.base_port, speedup=args.speedup,
                         model=DynamicsModel(args.model), outs=tuple(args.out),
                         log_level=args.log_level, bind=args.bind, vehicles_per_host=args.vehicles_per_host,
                         links=schedule_with_flags(args))
    signing = resolve_signing(no_signing=args.no_signing, key_file=args.signing_key, swarm=args.swarm, generate=True)
    config = dataclasses.replace(config, signing_key_file=signing.path)  # a key only once the flags are good
    _say(signing.note)
    timeout_s = getattr(args, "ready_timeout", None) or default_ready_timeout_s(len(starts))
    swarm = Swarm(config)
    signals_seen: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        signals_seen.append(signum)
        swarm.request_stop()

    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    handled = (signal.SIGINT, signal.SIGTERM, signal.SIGCHLD)
    old = {s: signal.signal(s, on_signal if s != signal.SIGCHLD else lambda *_: None) for s in handled}
    old_wakeup = signal.set_wakeup_fd(wake_w)
    try:
        return _run_swarm(swarm, timeout_s, signals_seen, wake_r)
    finally:
        codes = swarm.stop()
        if codes:
            _say("STOPPED " + " ".join(f"sysid={s}:{c}" for s, c in codes.items()))
        signal.set_wakeup_fd(old_wakeup)
        for s, h in old.items():
            signal.signal(s, h)
        os.close(wake_r)
        os.close(wake_w)


def _say(text: str) -> None:
    print(text, flush=True)


def _run_swarm(swarm: Swarm, timeout_s: float, signals_seen: list[int], wake_r: int) -> int:
    try:
        swarm.start()
    except PortInUseError as exc:
        print(f"mavswarm sitl: error: {exc}", file=sys.stderr, flush=True)
        return ExitCode.PORT_IN_USE
    _say(f"STARTED n={len(swarm.sysids)} hosts={len(swarm.host_pids)} base_port={swarm.config.base_port} "
         f"speedup={swarm.config.speedup} epoch={swarm.epoch_unix_s:.6f} "
         f"pids={','.join(str(p) for p in swarm.host_pids)}")
    try:
        swarm.wait_ready(timeout_s, on_ready=lambda s, p, t: _say(
            f"READY sysid={s} port={p} pid={swarm.pids[s]} after_s={t:.2f}"))
    except SwarmInterrupted:
        _say(f"STOPPING on {signal.Signals(signals_seen[0]).name} (before all were ready)")
        return ExitCode.OK
    except VehicleExitedError as exc:
        print(f"mavswarm sitl: error: {exc}; stopping the swarm", file=sys.stderr, flush=True)
        return ExitCode.VEHICLE_EXITED
    except NotReadyError as exc:
        print(f"mavswarm sitl: error: {exc}; stopping the swarm", file=sys.stderr, flush=True)
        return ExitCode.NOT_READY
    _say(f"ALL READY n={len(swarm.sysids)}")
    exited: list[VehicleExit] = []
    while not signals_seen:
        for e in swarm.poll():
            exited.append(e)
            left = len(swarm.host_pids) - len(exited)
            print(f"mavswarm sitl: error: {e.describe()} unexpectedly; "
                  + (f"the other {left} host(s) keep running" if left else "no host is left"),
                  file=sys.stderr, flush=True)
        if len(exited) == len(swarm.host_pids):
            return ExitCode.VEHICLE_EXITED
        # Block until a signal (SIGCHLD included) writes to the wake-up pipe; the timeout
        # is only a safety net in case a signal was coalesced.
        select.select([wake_r], [], [], 5.0)
        try:
            while os.read(wake_r, 512):
                pass
        except BlockingIOError:
            pass
    _say(f"STOPPING on {signal.Signals(signals_seen[0]).name}")
    return ExitCode.VEHICLE_EXITED if exited else ExitCode.OK
