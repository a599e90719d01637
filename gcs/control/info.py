"""The information pattern: what followers share with their neighbours (defined once; the
wire code maps to and from it in ``gcs.links.wire.header``)."""

from __future__ import annotations

import enum

__all__ = ["InfoPattern"]


class InfoPattern(enum.Enum):
    FULL = "full"  # Problem P2: neighbours share their whole plan
    LIMITED = "limited"  # Problem P3: neighbours share their first input only

    @property
    def problem(self) -> str:
        """The paper's name of the follower problem: "P2" or "P3"."""
        return "P2" if self is InfoPattern.FULL else "P3"
