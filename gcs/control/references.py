"""Reference trajectories for the leader: position, velocity and Euler angles as functions of time.

Every reference is a frozen, validated dataclass with one method that matters,
``sample(t_s) -> RefSample``, vectorised over ``t_s`` (a float gives (3,) arrays, an array of
shape S gives (*S, 3)), and the helper ``stacked(t0_s, sample_s, horizon)`` that returns the
``(horizon + 1, 6)`` array ``[p_enu_m, euler_rad]`` at ``t0 + h T``, h = 0..N, which the
leader's MPC (P1) takes as its reference over the horizon. Velocities are the exact time
derivatives of the positions (tested by finite differences), so a controller may use them as
feed-forward. World ENU, Euler ZYX (roll, pitch, yaw) as everywhere in mavswarm.

The defaults of :class:`LineReference` and :class:`SpiralReference` are the paper's eq. (27)
and eq. (28).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["RefSample", "Reference", "LineReference", "SpiralReference", "HoverReference",
           "FigureEightReference", "WaypointReference"]


def _vec3(value: Sequence[float] | np.ndarray, what: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be a finite 3-vector, got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _finite(name: str, value: float, *, positive: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if positive and value <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value}")


def _times(t_s: float | np.ndarray) -> np.ndarray:
    t = np.asarray(t_s, dtype=float)
    if not np.all(np.isfinite(t)):
        raise ValueError("reference time t_s must be finite")
    return t


@dataclass(frozen=True, slots=True)
class RefSample:
    """Reference at one or many times; each array has shape (..., 3)."""

    p_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    euler_rad: np.ndarray  # roll, pitch, yaw

    def __post_init__(self) -> None:
        shapes = {self.p_enu_m.shape, self.v_enu_m_s.shape, self.euler_rad.shape}
        if len(shapes) != 1 or self.p_enu_m.shape[-1:] != (3,):
            raise ValueError(f"RefSample: arrays must share a shape (..., 3), got {shapes}")


class Reference:
    """Base of all references: subclasses implement :meth:`_eval` (position, velocity, Euler
    angles at already validated times)."""

    __slots__ = ()

    def _eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover
        raise NotImplementedError

    def sample(self, t_s: float | np.ndarray) -> RefSample:
        return RefSample(*self._eval(_times(t_s)))

    def stacked(self, t0_s: float, sample_s: float, horizon: int) -> np.ndarray:
        """``(horizon + 1, 6)``: ``[p_enu_m, euler_rad]`` at ``t0 + h * sample_s``, h = 0..horizon."""
        _finite("t0_s", t0_s)
        _finite("sample_s", sample_s, positive=True)
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"horizon must be an int >= 1, got {horizon!r}")
        p, _v, euler = self._eval(t0_s + sample_s * np.arange(horizon + 1))
        return np.concatenate([p, euler], axis=-1)


def _constant_attitude(t: np.ndarray, yaw_rad: float, yaw_rate_rad_s: float = 0.0) -> np.ndarray:
    e = np.zeros(t.shape + (3,))
    e[..., 2] = yaw_rad + yaw_rate_rad_s * t
    return e


@dataclass(frozen=True, slots=True)
class LineReference(Reference):
    """Eq. (27) by default: ``p = start + velocity * t`` (0.2 t on every axis), Euler angles 0."""

    velocity_enu_m_s: tuple[float, float, float] = (0.2, 0.2, 0.2)
    start_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "velocity_enu_m_s", _vec3(self.velocity_enu_m_s, "LineReference.velocity_enu_m_s"))
        object.__setattr__(self, "start_enu_m", _vec3(self.start_enu_m, "LineReference.start_enu_m"))
        _finite("LineReference.yaw_rad", self.yaw_rad)

    def _eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v = np.broadcast_to(np.array(self.velocity_enu_m_s), t.shape + (3,)).copy()
        p = np.array(self.start_enu_m) + t[..., None] * np.array(self.velocity_enu_m_s)
        return p, v, _constant_attitude(t, self.yaw_rad)


@dataclass(frozen=True, slots=True)
class SpiralReference(Reference):
    """Eq. (28) by default: ``(R cos(w t), R sin(w t), c t)`` about ``center``; yaw ``psi0 + r t``.

    R = 10 m, w = 1/16 rad/s, c = 0.1 m/s, psi0 = pi/2, r = 0.001 rad/s.
    """

    radius_m: float = 10.0
    angular_rate_rad_s: float = 1.0 / 16.0
    climb_m_s: float = 0.1
    center_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw0_rad: float = math.pi / 2.0
    yaw_rate_rad_s: float = 0.001

    def __post_init__(self) -> None:
        _finite("SpiralReference.radius_m", self.radius_m, positive=True)
        for name in ("angular_rate_rad_s", "climb_m_s", "yaw0_rad", "yaw_rate_rad_s"):
            _finite(f"SpiralReference.{name}", getattr(self, name))
        object.__setattr__(self, "center_enu_m", _vec3(self.center_enu_m, "SpiralReference.center_enu_m"))

    def _eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = self.angular_rate_rad_s * t
        r, w = self.radius_m, self.angular_rate_rad_s
        p = np.stack([r * np.cos(a), r * np.sin(a), self.climb_m_s * t], axis=-1) + np.array(self.center_enu_m)
        v = np.stack([-r * w * np.sin(a), r * w * np.cos(a), np.full_like(t, self.climb_m_s)], axis=-1)
        return p, v, _constant_attitude(t, self.yaw0_rad, self.yaw_rate_rad_s)


@dataclass(frozen=True, slots=True)
class HoverReference(Reference):
    """Hold one point and heading."""

    p_enu_m: tuple[float, float, float] = (0.0, 0.0, 2.0)
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "p_enu_m", _vec3(self.p_enu_m, "HoverReference.p_enu_m"))
        _finite("HoverReference.yaw_rad", self.yaw_rad)

    def _eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = np.broadcast_to(np.array(self.p_enu_m), t.shape + (3,)).copy()
        return p, np.zeros(t.shape + (3,)), _constant_attitude(t, self.yaw_rad)


@dataclass(frozen=True, slots=True)
class FigureEightReference(Reference):
    """A horizontal lemniscate of Gerono at constant height:
    ``x = cx + a sin(w t)``, ``y = cy + b sin(w t) cos(w t)``, ``z = cz``, with ``w = 2 pi / period``.
    """

    center_enu_m: tuple[float, float, float] = (0.0, 0.0, 2.0)
    half_width_m: float = 4.0  # a
    half_height_m: float = 2.0  # b (the lobes' extent in y is b/2 each side)
    period_s: float = 40.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_enu_m", _vec3(self.center_enu_m, "FigureEightReference.center_enu_m"))
        _finite("FigureEightReference.half_width_m", self.half_width_m, positive=True)
        _finite("FigureEightReference.half_height_m", self.half_height_m, positive=True)
        _finite("FigureEightReference.period_s", self.period_s, positive=True)
        _finite("FigureEightReference.yaw_rad", self.yaw_rad)

    def _eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w = 2.0 * math.pi / self.period_s
        s, c = np.sin(w * t), np.cos(w * t)
        a, b = self.half_width_m, self.half_height_m
        p = np.stack([a * s, b * s * c, np.zeros_like(t)], axis=-1) + np.array(self.center_enu_m)
        v = np.stack([a * w * c, b * w * (c * c - s * s), np.zeros_like(t)], axis=-1)
        return p, v, _constant_attitude(t, self.yaw_rad)


@dataclass(frozen=True, slots=True)
class WaypointReference(Reference):
    """Piecewise-linear through ``points_enu_m`` at strictly increasing ``times_s``.

    Before the first time it holds the first point, after the last it holds the last one
    (velocity zero there). On a knot the velocity is that of the segment that starts there.
    """

    times_s: tuple[float, ...]
    points_enu_m: tuple[tuple[float, float, float], ...]
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        times = np.asarray(self.times_s, dtype=float)
        if times.ndim != 1 or times.size < 2 or not np.all(np.isfinite(times)):
            raise ValueError("WaypointReference.times_s must be at least two finite times")
        if not np.all(np.diff(times) > 0.0):
            raise ValueError(f"WaypointReference.times_s must increase strictly, got {times.tolist()}")
        if len(self.points_enu_m) != times.size:
            raise ValueError(f"WaypointReference: {times.size} times but {len(self.points_enu_m)} points")
        pts = tuple(_vec3(q, f"WaypointReference.points_enu_m[{k}]") for k, q in enumerate(self.points_enu_m))
        object.__setattr__(self, "times_s", tuple(float(x) for x in times))
        object.__setattr__(self, "points_enu_m", pts)
        _finite("WaypointReference.yaw_rad", self.yaw_rad)

    def _eval(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        times = np.array(self.times_s)
        pts = np.array(self.points_enu_m)
        seg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, times.size - 2)
        dt = times[seg + 1] - times[seg]
        slope = (pts[seg + 1] - pts[seg]) / dt[..., None]
        tc = np.clip(t, times[0], times[-1])
        p = pts[seg] + slope * (tc - times[seg])[..., None]
        inside = ((t >= times[0]) & (t < times[-1]))[..., None]
        v = np.where(inside, slope, 0.0)
        return p, v, _constant_attitude(t, self.yaw_rad)
