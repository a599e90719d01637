"""One colour per vehicle: a function of its sysid alone, the same everywhere, and
distinguishable across a swarm of 100+ (every MAVLink sysid gets its own)."""

from __future__ import annotations

import colorsys
import itertools
import math

import pytest

from web.colours import PALETTE_SIZE, vehicle_hex, vehicle_rgb


def _lab(rgb):
    """sRGB 0..255 -> CIELAB (D65), for perceptual distances."""
    def lin(c):
        c /= 255.0
        return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4
    r, g, b = (lin(float(c)) for c in rgb)
    x = (0.4124 * r + 0.3576 * g + 0.1805 * b) / 0.95047
    y = 0.2126 * r + 0.7152 * g + 0.0722 * b
    z = (0.0193 * r + 0.1192 * g + 0.9505 * b) / 1.08883
    f = lambda t: t ** (1 / 3) if t > 0.008856 else 7.787 * t + 16 / 116  # noqa: E731
    return 116 * f(y) - 16, 500 * (f(x) - f(y)), 200 * (f(y) - f(z))


def test_colour_is_deterministic_and_per_sysid():
    assert vehicle_rgb(7) == vehicle_rgb(7)
    r, g, b = vehicle_rgb(1)
    assert vehicle_hex(1) == f"#{r:02x}{g:02x}{b:02x}"
    assert vehicle_rgb(1)[0] > 150 and max(vehicle_rgb(1)[1:]) < 80  # the leader (sysid 1) is red


def test_every_mavlink_sysid_has_its_own_colour():
    colours = [vehicle_rgb(s) for s in range(1, 256)]
    assert PALETTE_SIZE >= 255
    assert len(set(colours)) == 255


def test_a_swarm_of_101_is_distinguishable_and_readable_on_white():
    labs = [_lab(vehicle_rgb(s)) for s in range(1, 102)]
    closest = min(math.dist(a, b) for a, b in itertools.combinations(labs, 2))
    assert closest > 8.0, closest  # CIELAB delta E: clearly different side by side
    for s in range(1, 102):
        assert _lab(vehicle_rgb(s))[0] <= 82.0  # none fades into the white page (L = 100)
        _, light, _ = colorsys.rgb_to_hls(*(c / 255 for c in vehicle_rgb(s)))
        assert light > 0.05  # nor into black


@pytest.mark.parametrize("bad", [0, 256, -1, True, 2.0, "3"])
def test_bad_sysid_is_refused(bad):
    with pytest.raises(ValueError):
        vehicle_rgb(bad)
