"""MAVLink telemetry logs (``.tlog``) written by the service's side of each vehicle link.

The format is pymavlink's / MAVProxy's: every record is an 8-byte big-endian timestamp in
microseconds since the UNIX epoch (wall clock) followed by one raw MAVLink packet, as sent or
received. ``pymavlink.mavutil.mavlink_connection("x.tlog")`` reads it back, and so do
MAVExplorer, QGroundControl and the like. Records are flushed at least every
``FLUSH_PERIOD_S`` (and at close): one write per packet cost the service more than its
decoding at a hundred vehicles, and an interrupted run still closes its logs (only a killed
one loses its last half second).

:class:`RecordingLink` is a :class:`~gcs.links.mavlink.link.MavlinkLink` that also writes
every packet it accepts from its vehicle and every packet it sends, but its own HEARTBEATs,
into a :class:`TlogWriter`. Tools that read flight modes from a log (pymavlink's
``mavflightmodes.py``, MAVExplorer's mode bands) check each HEARTBEAT against the mode known
for its *sender*; a ground station's HEARTBEAT (sysid 255, no mode) reads to them as a mode
change every second, so they would report the vehicle's modes wrongly (docs/mavlink.md).
It uses the link's ``packet_hook``, which sees every packet raw in both directions, also
the received ones the link skips without decoding (ATTITUDE, SYSTEM_TIME, ...), so the log
keeps every stream the vehicle sent.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from pathlib import Path
from typing import IO

from gcs.links.mavlink.link import MavlinkLink
from gcs.links.mavlink.peek import split_frames

__all__ = ["TlogWriter", "RecordingLink"]

log = logging.getLogger(__name__)

_STAMP = struct.Struct(">Q")
_HEARTBEAT_ID = 0


def _own_heartbeat(packet: bytes) -> bool:
    """A datagram the service sends that is a HEARTBEAT (and nothing else)."""
    frames = split_frames(packet)
    return frames is not None and len(frames) == 1 and frames[0].msgid == _HEARTBEAT_ID

FLUSH_PERIOD_S = 0.5  # wall


class TlogWriter:
    """Append ``stamp + packet`` records to ``path`` (thread-safe, flushed every FLUSH_PERIOD_S)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(self.path, "wb")
        self._lock = threading.Lock()
        self._flushed = time.monotonic()
        self.records = 0

    def write(self, packet: bytes, wall_unix_s: float | None = None) -> None:
        if not packet:
            return
        t = time.time() if wall_unix_s is None else wall_unix_s
        with self._lock:
            if self._file.closed:
                return
            self._file.write(_STAMP.pack(int(t * 1e6)) + bytes(packet))
            self.records += 1
            if time.monotonic() - self._flushed >= FLUSH_PERIOD_S:
                self._file.flush()
                self._flushed = time.monotonic()

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._file.close()


class RecordingLink(MavlinkLink):
    """A MavlinkLink that records both directions into ``tlog`` (closed with the link)."""

    def __init__(self, *args, tlog: TlogWriter, **kwargs) -> None:
        if "packet_hook" in kwargs:
            raise ValueError("RecordingLink takes no packet_hook: it uses the hook for its .tlog")
        self._tlog = tlog
        super().__init__(*args, packet_hook=self._record, **kwargs)  # hooked before the thread starts

    def _record(self, packet: bytes, received: bool) -> None:
        if received or not _own_heartbeat(packet):
            self._tlog.write(packet)

    def close(self) -> None:
        super().close()
        self._tlog.close()
