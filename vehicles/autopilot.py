"""The vehicle's onboard autopilot: arming, modes, failsafes and position hold, clock-free.

A state machine that behaves the way a PX4 SITL user expects, driven from outside:
``handle(t_s, command)`` for every command and setpoint (typed, decoded from MAVLink by
``vehicles/mavlink_io.py``), ``gcs_heartbeat(t_s)`` when a ground station is heard, and
``update(t_s, state, on_ground, rotor_rad_s)`` at every physics step, which returns the rotor
command. Time only ever comes in as ``t_s`` (simulated seconds); there is no clock and no I/O.

Modes (:class:`FlightMode`):

- HOLD: hold the position and yaw where the mode was entered (position cascade -> eq. (21)
  -> P4). Armed on the ground, HOLD idles the rotors at ``idle_omega_rad_s`` and waits: an
  armed vehicle that is not told to take off keeps idling, it is never auto-disarmed.
- TAKEOFF: climb to ``altitude_m`` above the position where the command came, then HOLD
  there. LAND: descend at ``land_speed_m_s`` over the entry point; on touch-down idle, and
  after ``land_disarm_delay_s`` on the ground disarm and fall back to HOLD.
- OFFBOARD: an external controller flies. RotorSetpoint (the leader's P1) goes to the motors
  as is (clipped to the limits) until the next one; AttitudeSetpoint (a follower's eq. (21)
  output) is tracked by P4. Entering needs arming and a setpoint newer than
  ``offboard_timeout_s`` (setpoints must stream first, as in PX4). Setpoints are applied only
  in OFFBOARD; while armed in HOLD they are refused but remembered, so the switch can follow.

Timed setpoints (``timed_setpoints`` >= 1, parameter ``COM_OF_TIMED``; off by default, so a
ground station's own timestamps mean nothing here, as on PX4): a setpoint whose ``stamp_s``
(the MAVLink message's time field, read as this vehicle's simulated time) lies ahead of the
clock by at most ``offboard_timeout_s`` is accepted at once but applied at the first
physics step at or after its stamp, exactly as a lock-step simulation applies u_k at t_k
(:mod:`sitl.offline`); one stamped now or in the past applies on arrival; one stamped
further ahead is refused (the sender's clock is not the vehicle's: nothing to plan on).
A controller that samples the state a little before t_k, predicts it to t_k and sends u_k
stamped t_k then sees its input act at t_k, whatever its solve and link times were. Up to
``_MAX_PENDING`` setpoints wait, in stamp order; a newer one for the same stamp replaces it.
With ``timed_setpoints`` = 2 (lockstep) the vehicle also waits for them: see
:meth:`Autopilot.lockstep_due`.

P4 samples on the absolute grid of simulated time (multiples of its sample time, like the
telemetry streams), so its phase relative to a controller's step grid does not depend on
when OFFBOARD was entered.

Failsafes (:class:`Failsafe`): offboard setpoints older than ``offboard_timeout_s`` in OFFBOARD
-> HOLD where the vehicle is; once a ground station has been heard, silence for longer than
``gcs_timeout_s`` while flying -> LAND. A failsafe stays reported until a mode command or
disarming clears it. STATUSTEXT-worthy events queue for :meth:`Autopilot.drain_events`.

``Autopilot.config`` may be replaced while running (the parameter protocol does): timeouts,
takeoff and landing settings, the idle speed and the setpoint tilt limit are read at use; the
gains, speed limits and P4 settings are built into their controllers once, in the constructor.
"""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass, field, fields

import numpy as np

from vehicles import frames
from vehicles.attitude_mpc import AttitudeMpc, AttitudeMpcConfig, AttitudeMpcResult, AttitudeMpcStatus
from vehicles.dynamics import KinematicView, gyro_omega
from vehicles.params import QuadParams
from vehicles.commands import (Arm, AttitudeSetpoint, Command, CommandResult, Failsafe, FlightMode, Land,
                               LandedState, Reply, RotorSetpoint, SetMode, Severity, Takeoff)
from vehicles.position_control import PositionController, PositionGains

__all__ = [
    "FlightMode", "LandedState", "Failsafe", "CommandResult", "Reply", "Severity",
    "Arm", "SetMode", "Takeoff", "Land", "RotorSetpoint", "AttitudeSetpoint", "Command",
    "AutopilotConfig", "Autopilot",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class AutopilotConfig:
    """Timeouts, speeds and gains (SI). Flat numbers, so they can be MAVLink parameters.

    Default gains are tuned for the paper's quad (Table 1) with the default P4 (25 Hz, whose
    10 deg attitude step takes ~0.5 s to 90 %: the horizontal loop must stay well below it,
    and ``kd_xy`` feeds back the acceleration the present attitude produces, which damps that
    lag). Measured on both plants: a 2 m horizontal step settles to 5 cm in 2.7 s with 2 cm
    overshoot; the 2 m takeoff in 2.8-2.9 s with < 5 mm overshoot, its climb bounded by
    U_tr's small upward margin (0.8 m/s^2, ERRATA.md item 7).
    """

    offboard_timeout_s: float = 0.5
    gcs_timeout_s: float = 3.0
    takeoff_altitude_m: float = 2.0
    max_takeoff_altitude_m: float = 100.0
    takeoff_done_tolerance_m: float = 0.1  # switch TAKEOFF -> HOLD this close to the target
    land_speed_m_s: float = 0.7
    land_disarm_delay_s: float = 1.0
    idle_omega_rad_s: float = 100.0  # armed on the ground; 0 keeps the rotors still
    max_speed_xy_m_s: float = 3.0
    max_speed_up_m_s: float = 1.5
    max_speed_down_m_s: float = 1.0
    kp_xy: float = 0.9
    kp_z: float = 1.5
    kv_xy: float = 4.5
    kv_z: float = 4.5
    kd_xy: float = 1.0
    kd_z: float = 0.0
    max_tilt_rad: float = math.radians(45.0)  # attitude setpoints beyond this are refused
    timed_setpoints: int = 0  # 1: a setpoint stamped ahead waits for its stamp; 2: and lockstep (COM_OF_TIMED)
    attitude_mpc: AttitudeMpcConfig = field(default_factory=AttitudeMpcConfig)

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "attitude_mpc":
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0.0:
                raise ValueError(f"AutopilotConfig.{f.name} must be a finite number >= 0, got {v!r}")
        for name in ("offboard_timeout_s", "gcs_timeout_s", "takeoff_altitude_m", "land_speed_m_s",
                     "takeoff_done_tolerance_m"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"AutopilotConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.takeoff_altitude_m > self.max_takeoff_altitude_m:
            raise ValueError("AutopilotConfig.takeoff_altitude_m exceeds max_takeoff_altitude_m")
        if self.land_speed_m_s > self.max_speed_down_m_s:
            raise ValueError("AutopilotConfig.land_speed_m_s exceeds max_speed_down_m_s")
        if self.timed_setpoints not in (0, 1, 2):
            raise ValueError(f"AutopilotConfig.timed_setpoints must be 0, 1 or 2, got {self.timed_setpoints!r}")
        if not 0.0 < self.max_tilt_rad < math.pi / 2:
            raise ValueError(f"AutopilotConfig.max_tilt_rad must be in (0, pi/2), got {self.max_tilt_rad!r}")
        if not isinstance(self.attitude_mpc, AttitudeMpcConfig):
            raise ValueError("AutopilotConfig.attitude_mpc must be an AttitudeMpcConfig")
        self.gains()  # validates the cascade's gains and limits (> 0 where they must be)

    def gains(self) -> PositionGains:
        return PositionGains(self.kp_xy, self.kp_z, self.kv_xy, self.kv_z, self.kd_xy, self.kd_z,
                             self.max_speed_xy_m_s, self.max_speed_up_m_s, self.max_speed_down_m_s)



_LANDED_AFTER_S = 0.5  # on the ground this long outside LAND -> ON_GROUND (idle in HOLD)
_REJECT_EVENT_PERIOD_S = 1.0  # at most one STATUSTEXT per rejection reason per this long
_MAX_EVENTS = 200  # undrained events beyond this are dropped (oldest first)
_REMEMBERED = "not in OFFBOARD: not applied (remembered for the switch)"  # HOLD's reply to a setpoint
_MAX_PENDING = 64  # timed setpoints waiting for their stamp (0.5 s ahead of a 100 Hz stream fits)
_STAMP_TOL_S = 1e-6  # a stamp within this of a physics step is that step (ms stamps, 4 ms steps)


class Autopilot:
    """One vehicle's onboard autopilot. See the module docstring for the behaviour."""

    def __init__(self, params: QuadParams, config: AutopilotConfig = AutopilotConfig()) -> None:
        if not isinstance(params, QuadParams) or not isinstance(config, AutopilotConfig):
            raise ValueError("Autopilot needs a QuadParams and an AutopilotConfig")
        self.params = params
        self.config = config
        self._position = PositionController(params, config.gains())
        self._mpc = AttitudeMpc(params, config.attitude_mpc)
        self._sample_s = config.attitude_mpc.sample_s
        self._armed = False
        self._mode = FlightMode.HOLD
        self._landed = LandedState.ON_GROUND
        self._failsafe = Failsafe.NONE
        self.home_enu_m = np.zeros(3)
        self._home_set = False
        self.hold_target_enu_m: np.ndarray | None = None
        self._hold_yaw_rad = 0.0
        self._takeoff_target_enu_m: np.ndarray | None = None
        self._land_xy_enu_m: np.ndarray | None = None
        self.last_attitude_result: AttitudeMpcResult | None = None
        self._events: collections.deque[tuple[int, str]] = collections.deque(maxlen=_MAX_EVENTS)
        self._reject_last_t: dict[str, float] = {}
        # last known physics (commands are judged against it)
        self._state: KinematicView | None = None
        self._on_ground = True
        self._ground_since_t: float | None = None
        self._touchdown_t: float | None = None  # LAND: when the ground was reached
        # offboard
        self._setpoint: RotorSetpoint | AttitudeSetpoint | None = None
        self._setpoint_t: float | None = None
        self._setpoint_stamp: float | None = None
        self._stamp_period_s: float | None = None  # between the last two stamps taken (lockstep)
        self._lockstep_skipped: float | None = None
        self._pending: list[tuple[float, RotorSetpoint | AttitudeSetpoint]] = []  # timed, by stamp
        self.late_setpoints = 0  # timed setpoints that arrived at or after their stamp
        # ground station
        self._gcs_t: float | None = None
        self._gcs_lost_latched = False
        # P4 schedule: its rotor output is held between samples
        self._next_solve_t: float | None = None
        self._held_omega = np.zeros(4)

    # ---- read-only state ----
    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> FlightMode:
        return self._mode

    @property
    def landed_state(self) -> LandedState:
        return self._landed

    @property
    def failsafe(self) -> Failsafe:
        return self._failsafe

    def drain_events(self) -> list[tuple[int, str]]:
        """(MAV_SEVERITY as int, text) since the last call: mode changes, failsafes, rejections."""
        out = list(self._events)
        self._events.clear()
        return out

    # ---- inputs ----
    def gcs_heartbeat(self, t_s: float) -> None:
        _check_time(t_s)
        if self._gcs_lost_latched:
            self._event(Severity.INFO, "GCS connection regained")
            self._gcs_lost_latched = False
        self._gcs_t = t_s

    def handle(self, t_s: float, command: object) -> Reply:
        """Act on one command or setpoint; the reply says whether it was taken and why not."""
        _check_time(t_s)
        if isinstance(command, (RotorSetpoint, AttitudeSetpoint)):
            return self._handle_setpoint(t_s, command)
        if isinstance(command, Arm):
            return self._handle_arm(t_s, command)
        if isinstance(command, SetMode):
            return self._handle_set_mode(t_s, command.mode)
        if isinstance(command, Takeoff):
            return self._handle_takeoff(t_s, command.altitude_m)
        if isinstance(command, Land):
            return self._handle_set_mode(t_s, FlightMode.LAND)
        return self._deny(t_s, f"unsupported command {type(command).__name__}", CommandResult.UNSUPPORTED)

    def update(self, t_s: float, state: KinematicView, on_ground: bool, rotor_rad_s: np.ndarray) -> np.ndarray:
        """One physics step: run failsafes and the active mode; returns the 4 rotor speeds (rad/s)."""
        _check_time(t_s)
        self._state = state
        self._on_ground = bool(on_ground)
        if not self._home_set:
            self.home_enu_m = np.array(state.p_enu_m, dtype=float)
            self._home_set = True
        if self._on_ground:
            if self._ground_since_t is None:
                self._ground_since_t = t_s
        else:
            self._ground_since_t = None
        if not self._armed:
            self._landed = LandedState.ON_GROUND if self._on_ground else LandedState.IN_AIR
            return np.zeros(4)
        if self._pending:
            self._apply_due(t_s)
        self._check_failsafes(t_s)
        if self._mode is FlightMode.OFFBOARD:
            return self._run_offboard(t_s, state, rotor_rad_s)
        if self._mode is FlightMode.TAKEOFF:
            return self._run_takeoff(t_s, state, rotor_rad_s)
        if self._mode is FlightMode.LAND:
            return self._run_land(t_s, state, rotor_rad_s)
        return self._run_hold(t_s, state, rotor_rad_s)

    # ---- commands ----
    def _handle_arm(self, t_s: float, cmd: Arm) -> Reply:
        if cmd.arm:
            if self._armed:
                return Reply(CommandResult.ACCEPTED, "already armed")
            if not self._on_ground and not cmd.force:
                return self._deny(t_s, "arming denied: not on the ground (use force)")
            self._armed = True
            self._failsafe = Failsafe.NONE
            self._mpc.reset()
            self._next_solve_t = None
            if self._state is not None:
                self.home_enu_m = np.array(self._state.p_enu_m, dtype=float)
                self._home_set = True
            self._mode = FlightMode.HOLD
            if self._on_ground:
                self._landed = LandedState.ON_GROUND
            else:
                self._landed = LandedState.IN_AIR
                self._set_hold_here()
            self._event(Severity.INFO, "Armed" + (" (forced)" if cmd.force else ""))
            return Reply(CommandResult.ACCEPTED)
        if not self._armed:
            return Reply(CommandResult.ACCEPTED, "already disarmed")
        grounded = self._on_ground or self._landed is LandedState.ON_GROUND
        if not grounded and not cmd.force:
            return self._deny(t_s, "disarming denied: in the air (use force)")
        self._disarm("Disarmed" + (" (forced)" if cmd.force else ""))
        return Reply(CommandResult.ACCEPTED)

    def _handle_takeoff(self, t_s: float, altitude_m: float | None) -> Reply:
        alt = self.config.takeoff_altitude_m if altitude_m is None else altitude_m
        if isinstance(alt, bool) or not isinstance(alt, (int, float)) or not math.isfinite(alt) \
                or not 0.0 < alt <= self.config.max_takeoff_altitude_m:
            return self._deny(t_s, f"takeoff denied: altitude {alt!r} m not in "
                                   f"(0, {self.config.max_takeoff_altitude_m:g}]")
        if not self._armed:
            return self._deny(t_s, "takeoff denied: disarmed")
        if self._landed is not LandedState.ON_GROUND:
            return self._deny(t_s, "takeoff denied: already in the air")
        p, yaw = self._here()
        self._takeoff_target_enu_m = p + np.array([0.0, 0.0, float(alt)])
        self._hold_yaw_rad = yaw
        self._enter(FlightMode.TAKEOFF, f"Takeoff to {alt:g} m")
        self._landed = LandedState.TAKING_OFF
        return Reply(CommandResult.ACCEPTED)

    def _handle_set_mode(self, t_s: float, mode: FlightMode) -> Reply:
        if not isinstance(mode, FlightMode):
            return self._deny(t_s, f"unknown mode {mode!r}", CommandResult.UNSUPPORTED)
        if mode is FlightMode.TAKEOFF:
            return self._handle_takeoff(t_s, None)
        if mode is self._mode and mode is not FlightMode.HOLD:
            return Reply(CommandResult.ACCEPTED, f"already in {mode.name}")
        if mode is FlightMode.OFFBOARD:
            if not self._armed:
                return self._deny(t_s, "OFFBOARD denied: disarmed")
            if not self._setpoint_recent(t_s):
                return self._deny(t_s, "OFFBOARD denied: no setpoint in the last "
                                       f"{self.config.offboard_timeout_s:g} s (stream setpoints first)")
            if self._setpoint is None:  # only timed ones, still waiting: nothing to fly until then
                return self._deny(t_s, "OFFBOARD denied: no setpoint applied yet (timed setpoints still "
                                       "waiting for their stamp; send one stamped 0 first)")
            self._enter(FlightMode.OFFBOARD, "Mode OFFBOARD")
            return Reply(CommandResult.ACCEPTED)
        if mode is FlightMode.LAND:
            if not self._armed:
                return self._deny(t_s, "LAND denied: disarmed")
            self._start_land("Landing")
            return Reply(CommandResult.ACCEPTED)
        self._set_hold_here()
        self._enter(FlightMode.HOLD, "Mode HOLD")
        return Reply(CommandResult.ACCEPTED)

    def _handle_setpoint(self, t_s: float, sp: RotorSetpoint | AttitudeSetpoint) -> Reply:
        problem = self._setpoint_problem(sp)
        if problem:
            return self._deny(t_s, f"setpoint rejected: {problem}", severity=Severity.ERROR,
                              key="invalid setpoint")
        if not self._armed:
            return self._deny(t_s, "setpoint rejected: disarmed")
        # keep a private copy: the caller may reuse its array
        if isinstance(sp, RotorSetpoint):
            sp = RotorSetpoint(np.array(sp.omega_rad_s, dtype=float).reshape(4), sp.stamp_s)
        else:
            sp = AttitudeSetpoint(frames.quat_normalize(np.array(sp.q_wxyz_enu_flu, dtype=float).reshape(4)),
                                  float(sp.thrust_n), sp.stamp_s)
        if self._mode not in (FlightMode.OFFBOARD, FlightMode.HOLD):
            return self._deny(t_s, f"setpoint rejected: not in OFFBOARD (mode {self._mode.name})")
        at = sp.stamp_s
        if self.config.timed_setpoints and at is not None:
            if t_s < at - _STAMP_TOL_S <= t_s + self.config.offboard_timeout_s:
                self._pending = [(a, q) for a, q in self._pending if abs(a - at) > _STAMP_TOL_S]
                self._pending.append((at, sp))
                self._pending.sort(key=lambda e: e[0])
                del self._pending[_MAX_PENDING:]  # full: the furthest ahead waits no more
                self._setpoint_t = t_s  # the stream is alive (offboard loss failsafe)
                if self._mode is FlightMode.HOLD:
                    return Reply(CommandResult.DENIED, _REMEMBERED)
                return Reply(CommandResult.ACCEPTED, f"applied at t = {at:.3f} s")
            if at > t_s + self.config.offboard_timeout_s:  # the sender's clock is not ours: nothing to plan on
                return self._deny(t_s, f"setpoint rejected: stamped {at - t_s:.3f} s ahead (more than "
                                       f"COM_OF_LOSS_T = {self.config.offboard_timeout_s:g} s)",
                                  severity=Severity.ERROR, key="setpoint stamped too far ahead")
            last = self._setpoint_stamp if self._setpoint_stamp is not None else -math.inf
            if at <= t_s + _STAMP_TOL_S and at > last + _STAMP_TOL_S:
                self.late_setpoints += 1  # a new stamp already due: it arrived late (a re-send is not)
        return self._take(t_s, sp)

    def _take(self, t_s: float, sp: RotorSetpoint | AttitudeSetpoint) -> Reply:
        """Make ``sp`` the current setpoint (OFFBOARD) or remember it for the switch (HOLD)."""
        prev = self._setpoint_stamp
        if sp.stamp_s is not None and prev is not None and sp.stamp_s > prev + _STAMP_TOL_S:
            self._stamp_period_s = sp.stamp_s - prev
        elif sp.stamp_s is None:
            self._stamp_period_s = None
        self._setpoint_stamp = sp.stamp_s
        if self._mode is FlightMode.OFFBOARD:
            if type(sp) is not type(self._setpoint):
                self._next_solve_t = None  # the next update solves P4 at once
            self._setpoint, self._setpoint_t = sp, t_s
            return Reply(CommandResult.ACCEPTED)
        self._setpoint, self._setpoint_t = sp, t_s  # HOLD: remembered so OFFBOARD can be entered
        return Reply(CommandResult.DENIED, _REMEMBERED)

    def lockstep_due(self) -> float | None:
        """Lockstep (``timed_setpoints`` = 2): the simulated time of the next timed setpoint of a
        regular stream (last stamp + the last stamp period) while none for it is waiting, in
        OFFBOARD; the vehicle process does not step past it until that setpoint is in (for a
        bounded wall time, then :meth:`skip_lockstep`). None: nothing to wait for. So a live
        controller's setpoint acts at its stamp however long its solve took, as PX4 SITL's
        lockstep keeps the simulator and the autopilot in step; real time then runs slower."""
        if self.config.timed_setpoints != 2 or self._mode is not FlightMode.OFFBOARD or not self._armed:
            return None
        last, period = self._setpoint_stamp, self._stamp_period_s
        if last is None or period is None or not 0.0 < period <= 1.0:
            return None
        due = last + period
        if self._lockstep_skipped is not None and abs(self._lockstep_skipped - due) < _STAMP_TOL_S:
            return None
        if any(at <= due + _STAMP_TOL_S for at, _ in self._pending):
            return None
        return due

    def skip_lockstep(self, due_s: float) -> None:
        """The setpoint due at ``due_s`` did not come in time: stop waiting for it."""
        self._lockstep_skipped = due_s

    def _apply_due(self, t_s: float) -> None:
        """Timed setpoints whose stamp has come: the latest of them becomes the setpoint (in a
        mode that no longer takes setpoints they are dropped)."""
        due = [sp for at, sp in self._pending if at <= t_s + _STAMP_TOL_S]
        if not due:
            return
        self._pending = [(at, sp) for at, sp in self._pending if at > t_s + _STAMP_TOL_S]
        if self._mode in (FlightMode.OFFBOARD, FlightMode.HOLD) and self._armed:
            received = self._setpoint_t
            self._take(t_s, due[-1])
            self._setpoint_t = received if received is not None else t_s

    def _setpoint_problem(self, sp: RotorSetpoint | AttitudeSetpoint) -> str:
        p = self.params
        if isinstance(sp, RotorSetpoint):
            w = _float_array(sp.omega_rad_s)
            if w is None or w.shape != (4,):
                return "rotor speeds must be 4 numbers"
            if not np.all(np.isfinite(w)):
                return "non-finite rotor speed"
            if np.any(w < -1e-9) or np.any(w > p.omega_max_rad_s * (1.0 + 1e-9)):
                return f"rotor speed outside [0, {p.omega_max_rad_s:g}] rad/s"
            return ""
        q = _float_array(sp.q_wxyz_enu_flu)
        if q is None or q.shape != (4,):
            return "attitude quaternion must be 4 numbers"
        f = sp.thrust_n
        if not np.all(np.isfinite(q)) or isinstance(f, bool) or not isinstance(f, (int, float, np.floating)) \
                or not math.isfinite(f):
            return "non-finite attitude or thrust"
        if abs(float(np.linalg.norm(q)) - 1.0) > 0.05:
            return "attitude quaternion is not a unit quaternion"
        if not 0.0 <= f <= p.thrust_max_n * (1.0 + 1e-9):
            return f"thrust {f:g} N outside [0, {p.thrust_max_n:.2f}] N"
        r = frames.quat_to_matrix(frames.quat_normalize(q))
        tilt = math.acos(max(-1.0, min(1.0, float(r[2, 2]))))
        if tilt > self.config.max_tilt_rad:
            return f"tilt {math.degrees(tilt):.0f} deg beyond {math.degrees(self.config.max_tilt_rad):.0f} deg"
        return ""

    # ---- modes ----
    def _run_hold(self, t_s: float, s: KinematicView, rotor: np.ndarray) -> np.ndarray:
        if self._landed is LandedState.ON_GROUND:
            if not self._on_ground:
                self._landed = LandedState.IN_AIR  # e.g. forced arm in the air
                self._set_hold_here()
            else:
                return self._idle()
        elif self._ground_for(t_s) >= _LANDED_AFTER_S:
            self._landed = LandedState.ON_GROUND
            return self._idle()
        if self.hold_target_enu_m is None:
            self._set_hold_here()
        return self._fly_to(t_s, s, rotor, self.hold_target_enu_m, None)

    def _run_takeoff(self, t_s: float, s: KinematicView, rotor: np.ndarray) -> np.ndarray:
        target = self._takeoff_target_enu_m
        if s.p_enu_m[2] >= target[2] - self.config.takeoff_done_tolerance_m:
            self.hold_target_enu_m = target.copy()
            self._landed = LandedState.IN_AIR
            self._enter(FlightMode.HOLD, "Takeoff complete: HOLD", keep_p4=True)
        return self._fly_to(t_s, s, rotor, target, None)

    def _run_land(self, t_s: float, s: KinematicView, rotor: np.ndarray) -> np.ndarray:
        if self._on_ground:
            if self._touchdown_t is None:
                self._touchdown_t = t_s
                self._landed = LandedState.ON_GROUND
                self._event(Severity.INFO, "Touch-down")
            if t_s - self._touchdown_t >= self.config.land_disarm_delay_s:
                self._disarm("Landing complete: disarmed")
                return np.zeros(4)
            return self._idle()
        self._touchdown_t = None
        self._landed = LandedState.LANDING
        target = np.array([self._land_xy_enu_m[0], self._land_xy_enu_m[1], s.p_enu_m[2]])
        return self._fly_to(t_s, s, rotor, target, -self.config.land_speed_m_s)

    def _run_offboard(self, t_s: float, s: KinematicView, rotor: np.ndarray) -> np.ndarray:
        if self._landed is LandedState.ON_GROUND and not self._on_ground:
            self._landed = LandedState.IN_AIR
        elif self._landed is not LandedState.ON_GROUND and self._ground_for(t_s) >= _LANDED_AFTER_S:
            self._landed = LandedState.ON_GROUND
        sp = self._setpoint
        if isinstance(sp, RotorSetpoint):
            return np.clip(np.asarray(sp.omega_rad_s, dtype=float),
                           self.params.omega_min_rad_s, self.params.omega_max_rad_s)
        if self._due(t_s):
            euler_ref = np.array(frames.quat_to_euler(frames.quat_normalize(sp.q_wxyz_enu_flu)))
            self._solve(s, rotor, euler_ref, float(sp.thrust_n))
        return self._held_omega.copy()

    # ---- helpers ----
    def _fly_to(self, t_s: float, s: KinematicView, rotor: np.ndarray, target: np.ndarray,
                vz_sp_m_s: float | None) -> np.ndarray:
        if self._due(t_s):
            cmd = self._position.command(s.p_enu_m, s.v_enu_m_s, s.euler_rad, rotor, target,
                                         self._hold_yaw_rad, vz_sp_m_s)
            self._solve(s, rotor, cmd.euler_ref_rad, cmd.thrust_n)
        return self._held_omega.copy()

    def _solve(self, s: KinematicView, rotor: np.ndarray, euler_ref: np.ndarray, thrust_n: float) -> None:
        eul = s.euler_rad
        if s.rotor_rad_s is None:  # the paper model: its rates already are Euler-angle rates
            rates = np.asarray(s.w_flu_rad_s, dtype=float)
        else:  # the rigid body reports body rates
            rates = frames.body_rates_to_euler_rates(float(eul[0]), float(eul[1]), s.w_flu_rad_s)
        euler_ref = np.array(euler_ref, dtype=float)
        euler_ref[2] = float(eul[2]) + frames.wrap_pi(euler_ref[2] - float(eul[2]))
        res = self._mpc.solve(eul, rates, euler_ref, thrust_n, float(gyro_omega(rotor)))
        if res.status is AttitudeMpcStatus.FAILED and (
                self.last_attitude_result is None or self.last_attitude_result.status is not AttitudeMpcStatus.FAILED):
            fb = getattr(res.fallback, "value", res.fallback)
            self._event(Severity.WARNING, f"Attitude MPC failed, fallback {fb}")
        self.last_attitude_result = res
        self._held_omega = np.asarray(res.omega_cmd_rad_s, dtype=float).copy()

    def _due(self, t_s: float) -> bool:
        """Whether P4 samples now; its output is held between samples (zero-order hold). After a
        sample off the grid (at once on a new kind of setpoint) the next is on the grid again."""
        if self._next_solve_t is not None and t_s < self._next_solve_t - 1e-6:
            return False
        self._next_solve_t = (math.floor(t_s / self._sample_s + 1e-6) + 1) * self._sample_s
        return True

    def _check_failsafes(self, t_s: float) -> None:
        if self._mode is FlightMode.OFFBOARD and not self._setpoint_recent(t_s):
            self._set_hold_here()
            self._enter(FlightMode.HOLD, f"Failsafe: offboard setpoints lost for more than "
                                         f"{self.config.offboard_timeout_s:g} s: HOLD",
                        severity=Severity.CRITICAL, failsafe=Failsafe.OFFBOARD_LOST)
        flying = self._landed is not LandedState.ON_GROUND
        if (self._gcs_t is not None and not self._gcs_lost_latched and flying
                and t_s - self._gcs_t > self.config.gcs_timeout_s):
            self._gcs_lost_latched = True
            msg = f"Failsafe: no GCS heartbeat for {self.config.gcs_timeout_s:g} s: LAND"
            if self._mode is FlightMode.LAND:
                self._failsafe = Failsafe.GCS_LOST
                self._event(Severity.CRITICAL, msg)
            else:
                self._start_land(msg, severity=Severity.CRITICAL, failsafe=Failsafe.GCS_LOST)

    def _start_land(self, text: str, severity: Severity = Severity.INFO,
                    failsafe: Failsafe = Failsafe.NONE) -> None:
        p, yaw = self._here()
        self._land_xy_enu_m = p[:2].copy()
        self._touchdown_t = None
        self._hold_yaw_rad = yaw
        self._enter(FlightMode.LAND, text, severity=severity, failsafe=failsafe)
        if self._landed is not LandedState.ON_GROUND:
            self._landed = LandedState.LANDING

    def _enter(self, mode: FlightMode, text: str, *, severity: Severity = Severity.INFO,
               failsafe: Failsafe = Failsafe.NONE, keep_p4: bool = False) -> None:
        if not keep_p4:
            self._mpc.reset()
            self._next_solve_t = None
        if mode is not FlightMode.OFFBOARD and self._mode is FlightMode.OFFBOARD:
            self._setpoint = None  # a new OFFBOARD needs a fresh stream
            self._setpoint_t = None
        self._mode = mode
        self._failsafe = failsafe
        if mode in (FlightMode.HOLD, FlightMode.OFFBOARD) and self._landed in (LandedState.TAKING_OFF,
                                                                                LandedState.LANDING):
            self._landed = LandedState.IN_AIR  # an interrupted takeoff or landing: flying now
        self._event(severity, text)

    def _disarm(self, text: str) -> None:
        self._armed = False
        self._mode = FlightMode.HOLD
        self._failsafe = Failsafe.NONE
        self._setpoint = self._setpoint_t = self._setpoint_stamp = self._stamp_period_s = None
        self._pending = []
        self._takeoff_target_enu_m = None
        self.hold_target_enu_m = None
        self._held_omega = np.zeros(4)
        self._mpc.reset()
        self._next_solve_t = None
        self._landed = LandedState.ON_GROUND if self._on_ground else LandedState.IN_AIR
        self._event(Severity.INFO, text)

    def _set_hold_here(self) -> None:
        p, yaw = self._here()
        self.hold_target_enu_m = p
        self._hold_yaw_rad = yaw

    def _here(self) -> tuple[np.ndarray, float]:
        if self._state is None:
            return self.home_enu_m.copy(), 0.0
        return np.array(self._state.p_enu_m, dtype=float), float(self._state.euler_rad[2])

    def _idle(self) -> np.ndarray:
        self._next_solve_t = None
        return np.full(4, min(max(self.config.idle_omega_rad_s, self.params.omega_min_rad_s),
                              self.params.omega_max_rad_s))

    def _ground_for(self, t_s: float) -> float:
        return 0.0 if self._ground_since_t is None else t_s - self._ground_since_t

    def _setpoint_recent(self, t_s: float) -> bool:
        return self._setpoint_t is not None and t_s - self._setpoint_t <= self.config.offboard_timeout_s

    def _event(self, severity: Severity, text: str) -> None:
        log.info("%s: %s", severity.name, text)
        self._events.append((int(severity), text))

    def _deny(self, t_s: float, reason: str, result: CommandResult = CommandResult.DENIED,
              severity: Severity = Severity.WARNING, key: str | None = None) -> Reply:
        """A refusal: the reply carries the reason; STATUSTEXT at most once a second per kind."""
        key = reason if key is None else key
        last = self._reject_last_t.get(key)
        if last is None or not 0.0 <= t_s - last < _REJECT_EVENT_PERIOD_S:
            if len(self._reject_last_t) > 64:
                self._reject_last_t.clear()
            self._reject_last_t[key] = t_s
            self._event(severity, reason)
        return Reply(result, reason)


def _check_time(t_s: float) -> None:
    if isinstance(t_s, bool) or not isinstance(t_s, (int, float, np.floating)) or not math.isfinite(t_s):
        raise ValueError(f"t_s must be a finite number of seconds, got {t_s!r}")


def _float_array(v: object) -> np.ndarray | None:
    try:
        return np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
