"""MAVProxy (the standard MAVLink command-line ground station) flies a real `mavswarm vehicle`.

MAVProxy runs as a real subprocess (``mavproxy.py --master=udpout:127.0.0.1:PORT``): it sends
its GCS heartbeats to the vehicle's port and the vehicle answers to that address. Its shell
reads commands from stdin; ``--non-interactive``/``--daemon`` would stop it reading stdin at
all (commands only from ``--cmd`` at start-up), so the test keeps MAVProxy's normal shell and
writes each command into a pipe once the output shows the previous step took effect.

MAVProxy names the mode from PX4's custom_mode (pymavlink's ``interpret_px4_mode``): our HOLD
is AUTO.LOITER, which MAVProxy shows as ``LOITER``, then ``TAKEOFF`` and ``LAND``. Modes are
set with MAV_CMD_DO_SET_MODE through MAVProxy's ``long`` command (see :func:`set_mode` for why
not ``mode NAME``). Altitude is read back through MAVProxy itself (``status LOCAL_POSITION_NED``
prints the last message it received), so the test sees what the operator would see.

Known MAVProxy quirks seen here (not vehicle faults):
- it tries to download parameters over MAVLink FTP first, prints ``FTP: request timed out``
  and falls back to PARAM_REQUEST_LIST (the vehicle has no FTP server);
- it prints ``fence breach`` once at start: its fence module starts out "healthy" and reports
  a breach when SYS_STATUS has no GEOFENCE bit, i.e. for every vehicle without a fence;
- ``takeoff ALT`` sends NAV_TAKEOFF with param7 = ALT, which PX4 (and the vehicle) read as
  AMSL, so the relative ``takeoff 2`` an ArduPilot user types is refused (PX4 would raise it
  to its minimum takeoff altitude instead); ``land`` sends DO_LAND_START (mission landing,
  unsupported here) rather than a mode change.
"""

from __future__ import annotations

import codecs
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.procs import VehicleProc, key_file, mavutil

pytestmark = pytest.mark.integration

SYSID = 6
SPEEDUP = 2.0
TIMEOUT_S = 40.0  # wall seconds per step; generous, the machine is shared
MAVPROXY = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which("mavproxy.py")
if MAVPROXY is None:
    pytest.skip("mavproxy.py not installed (pip install mavproxy)", allow_module_level=True)


class MavProxyProc:
    """A ``mavproxy.py`` subprocess in its own session: commands in on stdin, output collected by a thread."""

    def __init__(self, port: int, sysid: int, workdir: Path) -> None:
        workdir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, HOME=str(workdir), PYTHONUNBUFFERED="1")  # ~/.mavproxy and logs stay in tmp
        env.pop("DISPLAY", None)
        self.args = [sys.executable, MAVPROXY, f"--master=udpout:127.0.0.1:{port}",
                     f"--target-system={sysid}", "--source-system=255",
                     "--heartbeat-rate=4",  # wall Hz; the vehicle's GCS-lost timeout counts sped-up seconds
                     f"--state-basedir={workdir}", f"--logfile={workdir / 'mav.tlog'}"]
        self.proc = subprocess.Popen(self.args, cwd=workdir, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     start_new_session=True)  # own process group: stop() ends all of it
        self._out: list[str] = []
        self._cv = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        """Collect output as it comes (read1, not lines: the prompt "LOITER> " has no newline)."""
        decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")
        for chunk in iter(lambda: self.proc.stdout.read1(4096), b""):
            with self._cv:
                self._out.append(decoder.decode(chunk))
                self._cv.notify_all()

    @property
    def output(self) -> str:
        with self._cv:
            return "".join(self._out)

    def send(self, line: str) -> int:
        """Write one shell command; returns the output offset before it (to search only what follows)."""
        start = len(self.output)
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()
        return start

    def expect(self, pattern: str, since: int = 0, timeout_s: float = TIMEOUT_S) -> re.Match:
        """The first match of ``pattern`` in the output after offset ``since``; AssertionError after the deadline."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                m = rx.search("".join(self._out), since)
                if m:
                    return m
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise AssertionError(f"MAVProxy output has no /{pattern}/ (rc={self.proc.poll()}):\n"
                                         + "".join(self._out)[-4000:])
                self._cv.wait(min(left, 0.2))

    def local_z_up_m(self) -> float | None:
        """Height above the origin from the LOCAL_POSITION_NED MAVProxy last received (None: none yet)."""
        since = self.send("status LOCAL_POSITION_NED")
        try:
            m = self.expect(r"LOCAL_POSITION_NED \{[^}]*\bz : (-?[0-9.eE+-]+)", since, timeout_s=5.0)
        except AssertionError:
            return None
        return -float(m.group(1))

    def stop(self, grace_s: float = 10.0) -> int | None:
        """EOF on stdin ends MAVProxy's shell; then SIGTERM, SIGKILL to its process group (it may fork)."""
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
                self.proc.wait(grace_s)
            except (OSError, subprocess.TimeoutExpired):
                pass
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(self.proc.pid, sig)  # the group we created (start_new_session): ours only
            except ProcessLookupError:
                break
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                continue
        self._reader.join(grace_s)
        return self.proc.returncode


def set_mode(name: str) -> str:
    """MAVProxy's command for MAV_CMD_DO_SET_MODE to PX4 mode ``name`` (base_mode, main mode, sub mode).

    Not ``mode NAME``: in MAVProxy 1.8.75 that passes pymavlink's ``px4_map[NAME]`` tuple
    as param1 of COMMAND_LONG ("ERROR in command [...]: required argument is not a float")
    for any PX4 autopilot, so ``long`` sends the same command PX4's own mapping describes.
    """
    return "long DO_SET_MODE " + " ".join(str(v) for v in mavutil.px4_map[name])


def poll(mp: MavProxyProc, command: str, pattern: str, timeout_s: float = TIMEOUT_S) -> re.Match:
    """Repeat ``command`` (every ~1 s wall) until its output matches ``pattern``."""
    deadline = time.monotonic() + timeout_s
    while True:
        at = mp.send(command)
        try:
            return mp.expect(pattern, at, timeout_s=min(1.0, max(deadline - time.monotonic(), 0.01)))
        except AssertionError:
            if time.monotonic() >= deadline:
                raise


def set_param(mp: MavProxyProc, name: str, value: float) -> None:
    """``param set`` (silent on success, "Failed to set" otherwise), then read it back from the vehicle."""
    at = mp.send(f"param set {name} {value}")
    poll(mp, f"param fetch {name}", rf"{name} = {value:.7f}")  # `param fetch` prints "NAME = %.7f"
    assert "Failed to set" not in mp.output[at:], mp.output[at:]


def wait_mode(mp: MavProxyProc, name: str, since: int, timeout_s: float = TIMEOUT_S) -> None:
    """MAVProxy shows flight mode ``name`` (its prompt, or its "Mode NAME" line) after offset ``since``.

    MAVProxy announces a mode at most once per 2 s wall, so a short mode (LAND at a high
    speed-up) may never get its line; the prompt, reprinted after every command, always
    carries the present mode. ``status HEARTBEAT`` is the harmless command that makes it.
    """
    pattern = rf"(\bMode {name}\b|\b{name}> )"
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            mp.expect(pattern, since, timeout_s=0.5)
            return
        except AssertionError:
            if time.monotonic() >= deadline:
                raise
        mp.send("status HEARTBEAT")


def wait_altitude(mp: MavProxyProc, cond, what: str, timeout_s: float = TIMEOUT_S) -> float:
    """Poll MAVProxy's view of the height (every ~0.25 s wall plus the round trip) until ``cond`` holds."""
    deadline = time.monotonic() + timeout_s
    z = None
    while time.monotonic() < deadline:
        z = mp.local_z_up_m()
        if z is not None and cond(z):
            return z
        time.sleep(0.25)  # poll period between status queries (readiness is the height itself)
    raise AssertionError(f"MAVProxy never saw height {what} (last {z}):\n{mp.output[-3000:]}")


def test_mavproxy_discovers_reads_params_arms_takes_off_lands_disarms(tmp_path):
    with VehicleProc(SYSID, speedup=SPEEDUP) as v:
        mp = MavProxyProc(v.port, SYSID, tmp_path / "mavproxy")
        try:
            # Discovery: the heartbeat names the system and the PX4 mode (HOLD = AUTO.LOITER).
            mp.expect(rf"Detected vehicle {SYSID}:1")
            mp.expect(r"Mode LOITER")
            # Parameters: MAVProxy downloads the whole table (after its FTP attempt times out).
            n = int(mp.expect(r"Received (\d+) parameters", timeout_s=60.0).group(1))
            assert n >= 40
            at = mp.send("param show MIS_TAKEOFF_ALT")
            mp.expect(r"MIS_TAKEOFF_ALT\s+2(\.0+)?\b", at)
            at = mp.send("param show PHY_MASS_KG")
            mp.expect(r"PHY_MASS_KG\s+[0-9.]+", at)
            set_param(mp, "MIS_TAKEOFF_ALT", 2.5)
            assert mp.local_z_up_m() == pytest.approx(0.0, abs=0.05)

            at = mp.send("arm throttle")
            mp.expect(r"\bARMED\b", at)
            at = mp.send(set_mode("TAKEOFF"))  # climbs MIS_TAKEOFF_ALT, as QGroundControl's takeoff does
            mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", at)
            wait_mode(mp, "TAKEOFF", at)
            wait_altitude(mp, lambda z: z > 2.4, "> 2.4 m")
            wait_mode(mp, "LOITER", mp.expect(r"Mode TAKEOFF|TAKEOFF> ", at).end())  # takeoff complete: back to HOLD
            z = wait_altitude(mp, lambda z: abs(z - 2.5) < 0.1, "within 0.1 m of 2.5 m")
            assert z == pytest.approx(2.5, abs=0.1)

            at = mp.send(set_mode("LAND"))
            mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", at)
            wait_mode(mp, "LAND", at)
            wait_altitude(mp, lambda z: z < 0.05, "< 0.05 m (on the ground)")
            mp.expect(r"\bDISARMED\b", at)  # by the vehicle, COM_DISARM_LAND after touch-down

            # Second flight: MAVProxy's own `takeoff ALT` (NAV_TAKEOFF, param7 = ALT). PX4 reads
            # param7 as AMSL, and so does the vehicle, so ALT = home AMSL + 2 m; this time the
            # vehicle stays armed on the ground and MAVProxy's `disarm` ends the flight.
            set_param(mp, "COM_DISARM_LAND", 60.0)
            at = mp.send("status GLOBAL_POSITION_INT")
            home_amsl_m = int(mp.expect(r"GLOBAL_POSITION_INT \{[^}]*\balt : (-?\d+)", at).group(1)) / 1000.0
            at = mp.send("arm throttle")
            mp.expect(r"\bARMED\b", at)
            at = mp.send(f"takeoff {home_amsl_m + 2.0:.3f}")
            mp.expect(r"Got COMMAND_ACK: NAV_TAKEOFF: ACCEPTED", at)
            z = wait_altitude(mp, lambda z: abs(z - 2.0) < 0.1, "within 0.1 m of 2 m")
            at = mp.send(set_mode("LAND"))
            mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", at)
            wait_altitude(mp, lambda z: z < 0.05, "< 0.05 m (on the ground)")
            at = poll(mp, "disarm", r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED").start()  # once landed
            mp.expect(r"\bDISARMED\b", at)
        finally:
            rc = mp.stop()
            print(mp.output)  # the transcript, shown by pytest -s or on failure
        assert v.proc.poll() is None, v.logs()
        assert v.stop() == 0, v.logs()
    assert rc == 1, "MAVProxy ends its shell with sys.exit(1) on stdin EOF; anything else: it was killed"


def test_mavproxy_with_the_swarm_key_flies_a_signed_vehicle(tmp_path):
    """A vehicle with --signing-key refuses MAVProxy's commands until MAVProxy's signing module
    has the same passphrase (``signing key PASSPHRASE``); then it arms, takes off and lands.
    With ``set allow_unsigned 0`` MAVProxy also accepts only the vehicle's validly signed frames."""
    path, _ = key_file(tmp_path)
    with VehicleProc(SYSID, speedup=SPEEDUP, extra=["--signing-key", str(path)]) as v:
        mp = MavProxyProc(v.port, SYSID, tmp_path / "mavproxy")
        try:
            mp.expect(rf"Detected vehicle {SYSID}:1")  # telemetry is readable without the key
            at = mp.send("arm throttle")
            mp.expect(r"unsigned COMMAND_LONG 400 from 255 rejected", at)
            assert "ARMED" not in mp.output[at:].replace("DISARMED", "")
            at = mp.send(f"signing key {path.read_text().strip()}")
            mp.expect(r"Setup signing key", at)
            mp.send("set allow_unsigned 0")
            poll(mp, "arm throttle", r"\bARMED\b")
            at = mp.send(set_mode("TAKEOFF"))
            mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", at)
            wait_altitude(mp, lambda z: z > 1.9, "> 1.9 m")
            at = mp.send(set_mode("LAND"))
            mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", at)
            wait_altitude(mp, lambda z: z < 0.05, "< 0.05 m (on the ground)")
            mp.expect(r"\bDISARMED\b", at)
        finally:
            rc = mp.stop()
            print(mp.output)
        assert v.proc.poll() is None, v.logs()
        assert v.stop() == 0, v.logs()
    assert rc == 1
