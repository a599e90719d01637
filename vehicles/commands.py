"""The onboard autopilot's vocabulary: modes, states, failsafes, typed commands and replies.

The MAVLink adapter (``vehicles/mavlink_io.py``) decodes the wire into these, the autopilot
(``vehicles/autopilot.py``) acts on them, and the service's link decodes the same numbers
into the same names. No behaviour lives here.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

__all__ = [
    "FlightMode", "LandedState", "Failsafe", "CommandResult", "Reply", "Severity",
    "Arm", "SetMode", "Takeoff", "Land", "RotorSetpoint", "AttitudeSetpoint", "Command",
]


class FlightMode(enum.Enum):
    HOLD = "hold"  # position hold (PX4 AUTO.LOITER / POSCTL with centred sticks)
    TAKEOFF = "takeoff"
    OFFBOARD = "offboard"
    LAND = "land"


class LandedState(enum.Enum):
    ON_GROUND = "on_ground"
    TAKING_OFF = "taking_off"
    IN_AIR = "in_air"
    LANDING = "landing"


class Failsafe(enum.Enum):
    NONE = "none"
    OFFBOARD_LOST = "offboard_lost"
    GCS_LOST = "gcs_lost"


class CommandResult(enum.Enum):
    ACCEPTED = "accepted"
    DENIED = "denied"
    FAILED = "failed"
    UNSUPPORTED = "unsupported"


class Severity(enum.IntEnum):
    """MAV_SEVERITY values (common.xml), so events map 1:1 onto STATUSTEXT."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


@dataclass(frozen=True, slots=True)
class Reply:
    result: CommandResult
    reason: str = ""


# --- typed commands (the MAVLink adapter decodes into these; they are validated in handle()) ---

@dataclass(frozen=True, slots=True)
class Arm:
    arm: bool
    force: bool = False


@dataclass(frozen=True, slots=True)
class SetMode:
    mode: FlightMode


@dataclass(frozen=True, slots=True)
class Takeoff:
    altitude_m: float | None = None  # above the current position; None: the configured one


@dataclass(frozen=True, slots=True)
class Land:
    pass


@dataclass(frozen=True, slots=True)
class RotorSetpoint:
    """Four rotor speeds in rad/s (rotor numbering of eq. (3)-(4)), applied as they are.

    ``stamp_s``: the sender's timestamp in seconds (MAVLink ``time_usec``), None if it had
    none. Only a vehicle with timed setpoints on (``COM_OF_TIMED``) reads it, as the
    simulated time to apply the setpoint at (see :class:`vehicles.autopilot.Autopilot`)."""

    omega_rad_s: np.ndarray
    stamp_s: float | None = None


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """Attitude (body FLU -> world ENU, wxyz) and total thrust in N, tracked by P4.
    ``stamp_s`` as for :class:`RotorSetpoint` (MAVLink ``time_boot_ms``)."""

    q_wxyz_enu_flu: np.ndarray
    thrust_n: float
    stamp_s: float | None = None


Command = Arm | SetMode | Takeoff | Land | RotorSetpoint | AttitudeSetpoint
