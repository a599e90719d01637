"""MAVLink telemetry logs (``.tlog``) written by the service's side of each vehicle link.

The format is pymavlink's / MAVProxy's: every record is an 8-byte big-endian timestamp in
microseconds since the UNIX epoch (wall clock) followed by one raw MAVLink packet, as sent or
received. ``pymavlink.mavutil.mavlink_connection("x.tlog")`` reads it back, and so do
MAVExplorer, QGroundControl and the like. Each record is flushed as it is written, so an
interrupted run keeps everything up to its last packet.

:class:`RecordingLink` is a :class:`~gcs.links.mavlink_link.MavlinkLink` that also writes
every packet it accepts from its vehicle and every packet it sends into a :class:`TlogWriter`.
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

from gcs.links.mavlink_link import MavlinkLink

__all__ = ["TlogWriter", "RecordingLink"]

log = logging.getLogger(__name__)

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Append ``stamp + packet`` records to ``path`` (thread-safe, flushed per record)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(self.path, "wb")
        self._lock = threading.Lock()
        self.records = 0

    def write(self, packet: bytes, wall_unix_s: float | None = None) -> None:
        if not packet:
            return
        t = time.time() if wall_unix_s is None else wall_unix_s
        with self._lock:
            if self._file.closed:
                return
            self._file.write(_STAMP.pack(int(t * 1e6)) + bytes(packet))
            self._file.flush()
            self.records += 1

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
        self._tlog.write(packet)

    def close(self) -> None:
        super().close()
        self._tlog.close()
