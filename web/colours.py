"""One colour per vehicle, the same in every plot and in the 3D scene.

The colour is a function of the MAVLink system id alone, so it never changes when vehicles
join, leave or are listed in another order, and two viewers show a vehicle alike. The
palette is colorcet's Glasbey set with minimum chroma 20 and maximum CIELAB lightness 70:
256 categorical colours chosen to be as far apart as possible, none close to the white
page, the grey grid, or black (system ids 1..255 all get distinct colours).
"""

from __future__ import annotations

from functools import lru_cache

import colorcet

__all__ = ["vehicle_rgb", "vehicle_hex", "PALETTE_SIZE"]

_PALETTE: tuple[tuple[float, float, float], ...] = tuple(
    (float(r), float(g), float(b)) for r, g, b in colorcet.glasbey_bw_minc_20_maxl_70)
PALETTE_SIZE = len(_PALETTE)


@lru_cache(maxsize=512)
def vehicle_rgb(sysid: int) -> tuple[int, int, int]:
    """The vehicle's colour as 0..255 RGB; sysid 1 (the leader in every built-in scenario)
    is red. Raises ValueError for a sysid outside 1..255."""
    if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 255:
        raise ValueError(f"sysid must be an integer in 1..255, got {sysid!r}")
    r, g, b = _PALETTE[(sysid - 1) % PALETTE_SIZE]
    return round(255 * r), round(255 * g), round(255 * b)


def vehicle_hex(sysid: int) -> str:
    """The vehicle's colour as ``#rrggbb`` (for plots and HTML)."""
    r, g, b = vehicle_rgb(sysid)
    return f"#{r:02x}{g:02x}{b:02x}"
