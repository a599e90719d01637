"""The vehicle's parameters as one flat, named table (what the MAVLink parameter protocol shows).

Names are at most 16 characters (MAVLink's ``param_id``), values are REAL32 on the wire.
Where PX4 has a parameter with the same meaning and unit, its name is used, so ground
stations and SDKs that know PX4 find them (MAVSDK's ``get/set_takeoff_altitude`` uses
``MIS_TAKEOFF_ALT``, QGroundControl shows ``COM_OF_LOSS_T`` / ``COM_DL_LOSS_T``).

Three groups, each backed by a frozen dataclass, so every change is validated by the very
``__post_init__`` that validates a new instance:

- ``PHY_*``: the physical :class:`~vehicles.params.QuadParams` (Table 1). Settable at start
  only (``--param``): they define the plant, and the onboard controllers are built from them.
- the autopilot (:class:`~vehicles.autopilot.AutopilotConfig`): timeouts, takeoff and landing
  are writable while running (:data:`RUNTIME_WRITABLE`; the autopilot reads them from its
  ``config`` at use), the gains only at start (the position controller is built once).
- ``P4_*``: the onboard attitude MPC (:class:`~vehicles.attitude_mpc.AttitudeMpcConfig`),
  built once at start, so settable at start only. Weight triples appear per axis (_R, _P, _Y).
- ``SIM_SPEEDUP``: the simulation's speed-up (simulated seconds per wall second), writable
  while running (:data:`MIN_SPEEDUP` <= s <= :data:`MAX_SPEEDUP`); the vehicle process
  rebases its clock on a change so simulated time stays continuous. Its start value is
  ``--speedup``.

Every parameter has a range (:data:`RANGES`, the table in docs/mavlink.md), checked on every
write, at start (``--param``) and while running (PARAM_SET), before the records' own checks
(which relate fields to each other, e.g. the takeoff altitude to its maximum).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from vehicles.attitude_mpc import AttitudeMpcConfig
from vehicles.autopilot_config import AutopilotConfig
from vehicles.params import QuadParams

__all__ = ["ParamTable", "RUNTIME_WRITABLE", "RANGES", "MAX_NAME_LEN", "MIN_SPEEDUP", "MAX_SPEEDUP", "SPEEDUP_PARAM",
           "TIMED_PARAM"]

MAX_NAME_LEN = 16

_QUAD_NAMES = {
    "b_thrust": "PHY_B_THRUST", "d_drag": "PHY_D_DRAG", "arm_m": "PHY_ARM_M", "mass_kg": "PHY_MASS_KG",
    "ix_kg_m2": "PHY_IX", "iy_kg_m2": "PHY_IY", "iz_kg_m2": "PHY_IZ", "jr_kg_m2": "PHY_JR",
    "g_m_s2": "PHY_G", "omega_min_rad_s": "PHY_OMEGA_MIN", "omega_max_rad_s": "PHY_OMEGA_MAX",
    "rotor_tau_s": "PHY_ROTOR_TAU", "drag_lin_n_s_m": "PHY_DRAG_LIN",
}
_AP_NAMES = {
    "offboard_timeout_s": "COM_OF_LOSS_T", "gcs_timeout_s": "COM_DL_LOSS_T",
    "takeoff_altitude_m": "MIS_TAKEOFF_ALT", "max_takeoff_altitude_m": "AP_TKO_ALT_MAX",
    "takeoff_done_tolerance_m": "AP_TKO_TOL", "land_speed_m_s": "MPC_LAND_SPEED",
    "land_disarm_delay_s": "COM_DISARM_LAND", "idle_omega_rad_s": "AP_IDLE_OMEGA",
    "max_speed_xy_m_s": "MPC_XY_VEL_MAX", "max_speed_up_m_s": "MPC_Z_VEL_MAX_UP",
    "max_speed_down_m_s": "MPC_Z_VEL_MAX_DN", "max_tilt_rad": "AP_TILT_MAX_RAD",
    "timed_setpoints": "COM_OF_TIMED",
}
_P4_NAMES = {
    "sample_s": "P4_SAMPLE_S", "horizon": "P4_HORIZON", "q_angle": "P4_Q", "p_angle": "P4_P",
    "r_torque": "P4_R", "q_rate": "P4_Q_RATE", "thrust_headroom": "P4_HEADROOM",
    "eps_abs": "P4_EPS_ABS", "eps_rel": "P4_EPS_REL", "max_iter": "P4_MAX_ITER",
}
RUNTIME_WRITABLE = frozenset({"COM_OF_LOSS_T", "COM_DL_LOSS_T", "MIS_TAKEOFF_ALT", "MPC_LAND_SPEED",
                              "COM_DISARM_LAND", "SIM_SPEEDUP", "COM_OF_TIMED"})
SPEEDUP_PARAM = "SIM_SPEEDUP"
TIMED_PARAM = "COM_OF_TIMED"  # timed setpoints (vehicles.autopilot)
MAX_SPEEDUP = 50.0  # beyond this a 250 Hz plant cannot keep up on one core anyway
MIN_SPEEDUP = 0.01
_AXES = ("_R", "_P", "_Y")
_P4_WEIGHT = (0.0, 1e4)

RANGES: dict[str, tuple[float, float]] = {
    # the plant (start only): wide enough for any small multirotor, narrow enough to stay a plant
    "PHY_B_THRUST": (1e-7, 1e-3), "PHY_D_DRAG": (1e-9, 1e-4), "PHY_ARM_M": (0.05, 2.0), "PHY_MASS_KG": (0.1, 20.0),
    "PHY_IX": (1e-4, 10.0), "PHY_IY": (1e-4, 10.0), "PHY_IZ": (1e-4, 10.0), "PHY_JR": (0.0, 0.01),
    "PHY_G": (1.0, 30.0), "PHY_OMEGA_MIN": (0.0, 5000.0), "PHY_OMEGA_MAX": (10.0, 5000.0),
    "PHY_ROTOR_TAU": (0.001, 1.0), "PHY_DRAG_LIN": (0.0, 10.0),
    # failsafes, takeoff and landing (writable while running)
    "COM_OF_LOSS_T": (0.05, 10.0), "COM_DL_LOSS_T": (0.5, 300.0), "MIS_TAKEOFF_ALT": (0.1, 1000.0),
    "AP_TKO_ALT_MAX": (0.1, 1000.0), "AP_TKO_TOL": (0.01, 1.0), "MPC_LAND_SPEED": (0.1, 5.0),
    "COM_DISARM_LAND": (0.0, 600.0), "AP_IDLE_OMEGA": (0.0, 5000.0), "COM_OF_TIMED": (0.0, 2.0),
    # the position cascade (start only)
    "MPC_XY_VEL_MAX": (0.1, 20.0), "MPC_Z_VEL_MAX_UP": (0.1, 10.0), "MPC_Z_VEL_MAX_DN": (0.1, 10.0),
    "AP_KP_XY": (0.01, 20.0), "AP_KP_Z": (0.01, 20.0), "AP_KV_XY": (0.01, 50.0), "AP_KV_Z": (0.01, 50.0),
    "AP_KD_XY": (0.0, 20.0), "AP_KD_Z": (0.0, 20.0), "AP_TILT_MAX_RAD": (0.05, 1.5),
    # P4 (start only)
    "P4_SAMPLE_S": (0.004, 0.2), "P4_HORIZON": (1.0, 50.0),
    **{f"P4_{w}{a}": _P4_WEIGHT for w in ("Q", "P", "Q_RATE") for a in _AXES},
    **{f"P4_R{a}": (1e-6, 1e4) for a in _AXES},
    "P4_HEADROOM": (0.001, 0.45), "P4_SCHEDULE_TOL": (0.0, 1.0), "P4_EPS_ABS": (1e-9, 0.1),
    "P4_EPS_REL": (0.0, 0.1), "P4_MAX_ITER": (1.0, 100000.0),
    SPEEDUP_PARAM: (MIN_SPEEDUP, MAX_SPEEDUP),
}
"""Every parameter's [min, max] (inclusive; integers where the parameter is one)."""


@dataclass(frozen=True, slots=True)
class _Entry:
    name: str
    group: str  # "quad" | "ap" | "p4" | "sim"
    field: str
    index: int | None  # element of a triple, or None for a scalar
    integer: bool


def _auto_name(prefix: str, field_name: str) -> str:
    return (prefix + field_name.upper())[:MAX_NAME_LEN]


def _entries() -> tuple[_Entry, ...]:
    out: list[_Entry] = []
    groups = (("quad", QuadParams(), _QUAD_NAMES, "PHY_"), ("ap", AutopilotConfig(), _AP_NAMES, "AP_"),
              ("p4", AttitudeMpcConfig(), _P4_NAMES, "P4_"))
    for group, default, names, prefix in groups:
        for f in fields(default):
            v = getattr(default, f.name)
            base = names.get(f.name) or _auto_name(prefix, f.name)
            if isinstance(v, bool):
                continue
            if isinstance(v, (int, float)):
                out.append(_Entry(base, group, f.name, None, isinstance(v, int)))
            elif isinstance(v, tuple) and len(v) == 3 and all(isinstance(c, (int, float)) for c in v):
                out.extend(_Entry(base[:MAX_NAME_LEN - 2] + a, group, f.name, i, False) for i, a in enumerate(_AXES))
    out.append(_Entry(SPEEDUP_PARAM, "sim", "speedup", None, False))
    seen: set[str] = set()
    for e in out:
        if e.name in seen or len(e.name) > MAX_NAME_LEN:
            raise RuntimeError(f"parameter name clash or too long: {e.name}")  # a programming error
        seen.add(e.name)
    return tuple(out)


_ENTRIES = _entries()
_INDEX = {e.name: i for i, e in enumerate(_ENTRIES)}
if set(RANGES) != set(_INDEX):  # a programming error: every parameter needs its range
    raise RuntimeError(f"parameter ranges do not match the table: {sorted(set(RANGES) ^ set(_INDEX))}")


class ParamTable:
    """Current parameter values of one vehicle; every change is validated before it is kept."""

    def __init__(self, quad: QuadParams, config: AutopilotConfig, speedup: float = 1.0) -> None:
        lo, hi = RANGES[SPEEDUP_PARAM]
        if not (isinstance(speedup, (int, float)) and lo <= speedup <= hi):
            raise ValueError(f"speedup must be a number in [{lo:g}, {hi:g}], got {speedup!r}")
        self.quad = quad
        self.config = config
        self.speedup = float(speedup)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.name for e in _ENTRIES)

    def __len__(self) -> int:
        return len(_ENTRIES)

    def index(self, name: str) -> int:
        """Index of ``name`` (as in PARAM_VALUE.param_index), or -1 if there is no such parameter."""
        return _INDEX.get(name, -1)

    def name_at(self, index: int) -> str:
        return _ENTRIES[index].name

    def value(self, name: str) -> float:
        e = self._entry(name)
        v = getattr(self._group(e.group), e.field)
        return float(v if e.index is None else v[e.index])

    def set(self, name: str, value: float, *, running: bool) -> None:
        """Change one parameter; ValueError (naming the problem) leaves everything unchanged."""
        e = self._entry(name)
        if running and name not in RUNTIME_WRITABLE:
            raise ValueError(f"{name} is read-only while running")
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
        lo, hi = RANGES[name]
        if not lo <= value <= hi:
            raise ValueError(f"{name} must be in [{lo:g}, {hi:g}], got {value!r}")
        if e.group == "sim":
            self.speedup = float(value)
            return
        if e.integer:
            if float(value) != int(value):
                raise ValueError(f"{name} must be an integer, got {value!r}")
            new = int(value)
        else:
            new = float(value)
        target = self._group(e.group)
        if e.index is not None:
            triple = list(getattr(target, e.field))
            triple[e.index] = new
            new = tuple(triple)
        try:
            changed = replace(target, **{e.field: new})
            if e.group == "p4":
                config = replace(self.config, attitude_mpc=changed)
            elif e.group == "ap":
                config = changed
            else:
                config = self.config
        except ValueError as exc:
            raise ValueError(f"{name} = {value!r} rejected: {exc}") from None
        if e.group == "quad":
            self.quad = changed
        self.config = config

    def apply_assignments(self, assignments: list[str]) -> None:
        """``NAME=VALUE`` strings (the ``--param`` flag), applied at start, in order."""
        for text in assignments:
            name, sep, raw = text.partition("=")
            name = name.strip().upper()
            if not sep or not name:
                raise ValueError(f"--param expects NAME=VALUE, got {text!r}")
            try:
                value = float(raw)
            except ValueError:
                raise ValueError(f"--param {name}: not a number: {raw!r}") from None
            self.set(name, value, running=False)

    def _entry(self, name: str) -> _Entry:
        i = _INDEX.get(name)
        if i is None:
            raise ValueError(f"unknown parameter {name!r}")
        return _ENTRIES[i]

    def _group(self, group: str):
        return {"quad": self.quad, "ap": self.config, "p4": self.config.attitude_mpc, "sim": self}[group]
