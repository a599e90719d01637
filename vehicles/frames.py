"""The ONLY place for frame and attitude conventions.

Inside mavswarm: world ENU (x east, y north, z up), body FLU (x forward, y left, z up),
Euler angles ZYX (roll phi, pitch theta, yaw psi) with R = Rz(psi) Ry(theta) Rx(phi),
quaternions in (w, x, y, z) order, body to world. This is the paper's eq. (2): the thrust
axis is the third column of R, so a positive pitch tilts the thrust toward +x.

On the MAVLink wire only: world NED, body FRD. The two world frames are related by the
constant permutation T_NED_ENU (swap x and y, negate z), the two body frames by
T_FLU_FRD = diag(1, -1, -1), so R_ned_frd = T_NED_ENU @ R_enu_flu @ T_FLU_FRD.
Consequences: roll keeps its sign, pitch and yaw (and their rates) change sign, and
yaw_ned = pi/2 - yaw_enu.

Local <-> geodetic uses an azimuthal-equidistant projection about a fixed home, as PX4's
map_projection does; it is exact enough for the few hundred metres a SITL swarm flies.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "T_NED_ENU", "T_FLU_FRD", "enu_to_ned", "ned_to_enu", "flu_to_frd", "frd_to_flu",
    "euler_to_matrix", "matrix_to_euler", "quat_to_matrix", "matrix_to_quat",
    "euler_to_quat", "quat_to_euler", "quat_multiply", "quat_normalize",
    "quat_enu_flu_to_ned_frd", "quat_ned_frd_to_enu_flu",
    "euler_enu_to_ned", "euler_ned_to_enu", "yaw_enu_to_ned", "yaw_ned_to_enu",
    "wrap_pi", "local_ned_to_geodetic", "geodetic_to_local_ned", "EARTH_RADIUS_M", "MAP_RANGE_M",
    "body_rates_to_euler_rates", "euler_rates_to_body_rates",
    "rows_enu_to_ned", "rows_flu_to_frd", "rows_euler_to_quat", "rows_quat_to_euler",
    "rows_quat_enu_flu_to_ned_frd", "rows_euler_enu_to_ned",
]

# x_ned = T_NED_ENU @ x_enu (its own inverse).
T_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# x_flu = T_FLU_FRD @ x_frd (its own inverse).
T_FLU_FRD = np.diag([1.0, -1.0, -1.0])
EARTH_RADIUS_M = 6_371_000.0
MAP_RANGE_M = 10_000.0  # the flat-earth map (local_ned_to_geodetic) is used within +- this of the origin


def enu_to_ned(v_enu: Sequence[float] | np.ndarray) -> np.ndarray:
    """A world vector (position, velocity, acceleration) from ENU to NED: (y, x, -z)."""
    return np.array([v_enu[1], v_enu[0], -v_enu[2]], dtype=float)


def ned_to_enu(v_ned: Sequence[float] | np.ndarray) -> np.ndarray:
    """A world vector from NED to ENU (the same permutation)."""
    return np.array([v_ned[1], v_ned[0], -v_ned[2]], dtype=float)


def flu_to_frd(v_flu: Sequence[float] | np.ndarray) -> np.ndarray:
    """A body vector (angular rate, force, torque) from FLU to FRD: (x, -y, -z)."""
    return np.array([v_flu[0], -v_flu[1], -v_flu[2]], dtype=float)


def frd_to_flu(v_frd: Sequence[float] | np.ndarray) -> np.ndarray:
    """A body vector from FRD to FLU (the same sign flip)."""
    return np.array([v_frd[0], -v_frd[1], -v_frd[2]], dtype=float)


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle into [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def euler_to_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll): body to world, for either frame pair."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def matrix_to_euler(r: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a ZYX rotation matrix; pitch in [-pi/2, pi/2]."""
    pitch = math.asin(max(-1.0, min(1.0, -float(r[2, 0]))))
    roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
    yaw = math.atan2(float(r[1, 0]), float(r[0, 0]))
    return roll, pitch, yaw


def quat_normalize(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0; raises on a zero or non-finite input."""
    qa = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(qa))
    if qa.shape != (4,) or not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"not a usable quaternion: {q!r}")
    qa = qa / n
    return -qa if qa[0] < 0.0 else qa


def quat_to_matrix(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(c) for c in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    tr = float(r[0, 0] + r[1, 1] + r[2, 2])
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    return quat_normalize(q)


def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of ZYX Euler angles."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return quat_normalize([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def quat_to_euler(q: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw) of a quaternion (w, x, y, z): matrix_to_euler of
    quat_to_matrix, on the five matrix entries it reads (no matrix built: every telemetry
    sample of a big swarm comes through here)."""
    w, x, y, z = (float(c) for c in q)
    pitch = math.asin(max(-1.0, min(1.0, -(2 * (x * z - w * y)))))
    roll = math.atan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    yaw = math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quat_multiply(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> np.ndarray:
    """Hamilton product a * b, both (w, x, y, z)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def _swap_frames(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """q_a * q * q_b, with q_a (180 deg about (1, 1, 0)/sqrt 2) = T_NED_ENU and q_b (180 deg
    about x) = T_FLU_FRD: the same map both ways (each is its own inverse), normalised, w >= 0."""
    w, x, y, z = (float(c) for c in q)
    qs = (w + z, x + y, x - y, w - z)  # (times -1/sqrt 2, which the normalisation takes out)
    n = math.sqrt(qs[0] * qs[0] + qs[1] * qs[1] + qs[2] * qs[2] + qs[3] * qs[3])
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"not a usable quaternion: {q!r}")
    if qs[0] < 0.0:
        n = -n
    return np.array([qs[0] / n, qs[1] / n, qs[2] / n, qs[3] / n])


def quat_enu_flu_to_ned_frd(q_enu_flu: Sequence[float] | np.ndarray) -> np.ndarray:
    """Body-to-world attitude from ENU/FLU (inside) to NED/FRD (MAVLink)."""
    return _swap_frames(q_enu_flu)


def quat_ned_frd_to_enu_flu(q_ned_frd: Sequence[float] | np.ndarray) -> np.ndarray:
    """Body-to-world attitude from NED/FRD (MAVLink) to ENU/FLU (inside)."""
    return _swap_frames(q_ned_frd)


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading: ENU yaw is from east, counter-clockwise; NED yaw from north, clockwise."""
    return wrap_pi(math.pi / 2.0 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Inverse of yaw_enu_to_ned (the same map)."""
    return wrap_pi(math.pi / 2.0 - yaw_ned_rad)


def euler_enu_to_ned(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float]:
    """ZYX Euler angles of the same attitude in NED/FRD: (roll, -pitch, pi/2 - yaw)."""
    return matrix_to_euler(T_NED_ENU @ euler_to_matrix(roll_rad, pitch_rad, yaw_rad) @ T_FLU_FRD)


def euler_ned_to_enu(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float]:
    """ZYX Euler angles of the same attitude in ENU/FLU (inverse of euler_enu_to_ned)."""
    return matrix_to_euler(T_NED_ENU @ euler_to_matrix(roll_rad, pitch_rad, yaw_rad) @ T_FLU_FRD)


def local_ned_to_geodetic(p_ned_m: Sequence[float] | np.ndarray, home_lat_deg: float, home_lon_deg: float,
                          home_alt_m: float) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m AMSL) of a local NED position about a home."""
    lat0 = math.radians(home_lat_deg)
    lon0 = math.radians(home_lon_deg)
    x, y = p_ned_m[0] / EARTH_RADIUS_M, p_ned_m[1] / EARTH_RADIUS_M
    c = math.hypot(x, y)
    if c < 1e-15:
        lat, lon = lat0, lon0
    else:
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
        lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
    return math.degrees(lat), math.degrees(lon), home_alt_m - float(p_ned_m[2])


def geodetic_to_local_ned(lat_deg: float, lon_deg: float, alt_m: float, home_lat_deg: float,
                          home_lon_deg: float, home_alt_m: float) -> np.ndarray:
    """Local NED position of a geodetic point about a home (inverse of the above)."""
    lat0, lon0 = math.radians(home_lat_deg), math.radians(home_lon_deg)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    cos_c = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * math.cos(lon - lon0)
    c = math.acos(max(-1.0, min(1.0, cos_c)))
    k = 1.0 if c < 1e-15 else c / math.sin(c)
    north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * math.cos(lon - lon0))
    east = k * math.cos(lat) * math.sin(lon - lon0)
    return np.array([north * EARTH_RADIUS_M, east * EARTH_RADIUS_M, home_alt_m - alt_m])


def body_rates_to_euler_rates(roll_rad: float, pitch_rad: float, w_body: Sequence[float] | np.ndarray) -> np.ndarray:
    """ZYX Euler-angle rates (droll, dpitch, dyaw) from body rates (FLU with ENU, or FRD with NED).

    d(euler)/dt = W(roll, pitch) w with W = [[1, sr tp, cr tp], [0, cr, -sr], [0, sr/cp, cr/cp]];
    singular at pitch = +-pi/2 (raises there). The paper's model treats the two as equal,
    which holds only near level flight; the rigid-body plant reports body rates.
    """
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    if abs(cp) < 1e-9:
        raise ValueError(f"Euler rates undefined at pitch = {pitch_rad!r} rad (gimbal lock)")
    wx, wy, wz = (float(c) for c in w_body)
    return np.array([
        wx + (sr * wy + cr * wz) * sp / cp,
        cr * wy - sr * wz,
        (sr * wy + cr * wz) / cp,
    ])


def euler_rates_to_body_rates(roll_rad: float, pitch_rad: float,
                              euler_rates: Sequence[float] | np.ndarray) -> np.ndarray:
    """Body rates from ZYX Euler-angle rates: w = W^-1 d(euler)/dt (inverse of the above).

    W^-1 = [[1, 0, -sp], [0, cr, sr cp], [0, -sr, cr cp]]; defined at every attitude.
    """
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    dr, dp, dy = (float(c) for c in euler_rates)
    return np.array([dr - sp * dy, cr * dp + sr * cp * dy, -sr * dp + cr * cp * dy])


# ---- the same conversions on (N, k) arrays, one row per vehicle (telemetry of many vehicles at
# once; closed forms, equal to the functions above to rounding: tests/unit/test_frames.py) ----

_SQRT_HALF = math.sqrt(0.5)


def rows_enu_to_ned(v_enu: np.ndarray) -> np.ndarray:
    """:func:`enu_to_ned` of each row of an (N, 3) array."""
    return v_enu[:, [1, 0, 2]] * np.array([1.0, 1.0, -1.0])


def rows_flu_to_frd(v_flu: np.ndarray) -> np.ndarray:
    """:func:`flu_to_frd` of each row of an (N, 3) array."""
    return v_flu * np.array([1.0, -1.0, -1.0])


def rows_euler_to_quat(euler_rad: np.ndarray) -> np.ndarray:
    """:func:`euler_to_quat` of each row (roll, pitch, yaw) of an (N, 3) array: (N, 4), w >= 0."""
    h = 0.5 * euler_rad
    c, s = np.cos(h), np.sin(h)
    cr, cp, cy, sr, sp, sy = c[:, 0], c[:, 1], c[:, 2], s[:, 0], s[:, 1], s[:, 2]
    q = np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                  cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=1)
    return _rows_unit_w_positive(q)


def rows_quat_to_euler(q: np.ndarray) -> np.ndarray:
    """:func:`quat_to_euler` of each row (w, x, y, z) of an (N, 4) array of unit quaternions."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r20 = 2 * (x * z - w * y)
    roll = np.arctan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(-r20, -1.0, 1.0))
    yaw = np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=1)


def rows_quat_enu_flu_to_ned_frd(q_enu_flu: np.ndarray) -> np.ndarray:
    """:func:`quat_enu_flu_to_ned_frd` of each row of an (N, 4) array: q_ned_enu * q * q_flu_frd,
    with q_ned_enu = (0, 1, 1, 0) / sqrt(2) and q_flu_frd = (0, 1, 0, 0); w >= 0."""
    w, x, y, z = q_enu_flu[:, 0], q_enu_flu[:, 1], q_enu_flu[:, 2], q_enu_flu[:, 3]
    q = _SQRT_HALF * np.stack([w + z, x + y, x - y, w - z], axis=1)
    return _rows_unit_w_positive(q)


def rows_euler_enu_to_ned(euler_rad: np.ndarray) -> np.ndarray:
    """:func:`euler_enu_to_ned` of each row: (roll, -pitch, pi/2 - yaw wrapped to [-pi, pi))."""
    yaw = (math.pi / 2.0 - euler_rad[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
    return np.stack([euler_rad[:, 0], -euler_rad[:, 1], yaw], axis=1)


def _rows_unit_w_positive(q: np.ndarray) -> np.ndarray:
    q = q / np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
    return np.where(q[:, :1] < 0.0, -q, q)
