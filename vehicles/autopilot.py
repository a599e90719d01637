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
disarming clears it. Both timers count simulated time less ``deaf_s``, the time the vehicle
could not hear (its host replaying lost time after a stall, :mod:`vehicles.host`), so a stall
never turns into a failsafe. When offboard control stops (OFFBOARD left, by command or
failsafe, or disarmed) ``timed_setpoints`` goes back to 0. STATUSTEXT-worthy events queue for
:meth:`Autopilot.drain_events`.

The settings and the limits a setpoint must respect live in :mod:`vehicles.autopilot_config`.
``Autopilot.config`` may be replaced while running (the parameter protocol does): timeouts,
takeoff and landing settings, the idle speed and the setpoint tilt limit are read at use; the
gains, speed limits and P4 settings are built into their controllers once, in the constructor.
"""

from __future__ import annotations

import collections
import logging
import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from vehicles import frames
from vehicles.attitude_mpc import AttitudeMpc, AttitudeMpcResult, AttitudeMpcStatus
from vehicles.autopilot_config import AutopilotConfig, setpoint_problem
from vehicles.commands import (
    Arm,
    AttitudeSetpoint,
    Command,
    CommandResult,
    Failsafe,
    FlightMode,
    Land,
    LandedState,
    Reply,
    RotorSetpoint,
    SetMode,
    Severity,
    Takeoff,
)
from vehicles.dynamics import KinematicView, gyro_omega
from vehicles.params import QuadParams
from vehicles.position_control import PositionController

__all__ = [
    "FlightMode", "LandedState", "Failsafe", "CommandResult", "Reply", "Severity",
    "Arm", "SetMode", "Takeoff", "Land", "RotorSetpoint", "AttitudeSetpoint", "Command",
    "AutopilotConfig", "Autopilot",
]

log = logging.getLogger(__name__)


_LANDED_AFTER_S = 0.5  # on the ground this long outside LAND -> ON_GROUND (idle in HOLD)
_REJECT_EVENT_PERIOD_S = 1.0  # at most one STATUSTEXT per rejection reason per this long
_MAX_EVENTS = 200  # undrained events beyond this are dropped (oldest first)
_REMEMBERED = "not in OFFBOARD: not applied (remembered for the switch)"  # HOLD's reply to a setpoint
_MAX_PENDING = 64  # timed setpoints waiting for their stamp (0.5 s ahead of a 100 Hz stream fits)
_STAMP_TOL_S = 1e-6  # a stamp within this of a physics step is that step (ms stamps, 4 ms steps)
_WAKE_EARLY_S = 1e-5  # wake_s lies this far before a deadline (> every tolerance above, << a step)


class Autopilot:
    """One vehicle's onboard autopilot. See the module docstring for the behaviour."""

    def __init__(self, params: QuadParams, config: AutopilotConfig = AutopilotConfig(), *,
                 timer: Callable[[], float] | None = None) -> None:
        """``timer`` (e.g. ``time.perf_counter``) times each P4 solve call (its result's
        ``solve_time_s``; without one that is the QP back-end's own time)."""
        if not isinstance(params, QuadParams) or not isinstance(config, AutopilotConfig):
            raise ValueError("Autopilot needs a QuadParams and an AutopilotConfig")
        self.params = params
        self._wake_s = -math.inf  # see wake_s: the next update that may change anything
        self.deaf_s = 0.0  # simulated seconds the vehicle could not hear (set by its fleet; see _heard)
        self._config = config
        self._position = PositionController(params, config.gains())
        self._mpc = AttitudeMpc(params, config.attitude_mpc, timer=timer)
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

    @property
    def config(self) -> AutopilotConfig:
        return self._config

    @config.setter
    def config(self, config: AutopilotConfig) -> None:
        """Replace the settings read at use (the parameter protocol does, while running)."""
        self._config = config
        self._wake_s = -math.inf

    @property
    def wake_s(self) -> float:
        """The simulated time from which :meth:`update` may do more than return its last output
        again (-inf: at the next physics step; inf: not before an input).

        Between inputs (:meth:`handle`, :meth:`gcs_heartbeat`, a new ``config``) and changes of
        ground contact, every deadline the autopilot has is known: the next P4 sample, a timed
        setpoint's stamp, the offboard- and GCS-loss timeouts, the landed-state and disarm
        delays. Until the earliest of them an update only repeats the held rotor command, so
        a caller may skip the physics steps with ``t_s < wake_s`` at which ``on_ground`` did
        not change, and get the same result bit for bit (tests/unit/test_autopilot_wake.py).
        TAKEOFF watches its altitude at every step."""
        return self._wake_s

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
        self._wake_s = -math.inf
        if self._gcs_lost_latched:
            self._event(Severity.INFO, "GCS connection regained")
            self._gcs_lost_latched = False
        self._gcs_t = self._heard(t_s)

    def handle(self, t_s: float, command: object) -> Reply:
        """Act on one command or setpoint; the reply says whether it was taken and why not."""
        _check_time(t_s)
        self._wake_s = -math.inf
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

    def observe(self, t_s: float, state: KinematicView, on_ground: bool) -> None:
        """The vehicle's present state, which commands are judged against (:meth:`update` does
        this first; a caller that skips updates calls it before :meth:`handle`)."""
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

    def update(self, t_s: float, state: KinematicView, on_ground: bool, rotor_rad_s: np.ndarray) -> np.ndarray:
        """One physics step: run failsafes and the active mode; returns the 4 rotor speeds (rad/s).

        Only needed at the steps :attr:`wake_s` says (and where ``on_ground`` changed)."""
        self.observe(t_s, state, on_ground)
        out = self._update(t_s, state, rotor_rad_s)
        self._wake_s = self._next_wake()
        return out

    def _update(self, t_s: float, state: KinematicView, rotor_rad_s: np.ndarray) -> np.ndarray:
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
        alt = self._config.takeoff_altitude_m if altitude_m is None else altitude_m
        if isinstance(alt, bool) or not isinstance(alt, (int, float)) or not math.isfinite(alt) \
                or not 0.0 < alt <= self._config.max_takeoff_altitude_m:
            return self._deny(t_s, f"takeoff denied: altitude {alt!r} m not in "
                                   f"(0, {self._config.max_takeoff_altitude_m:g}]")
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
                                       f"{self._config.offboard_timeout_s:g} s (stream setpoints first)")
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
        problem = setpoint_problem(sp, self.params, self._config.max_tilt_rad)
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
        if self._config.timed_setpoints and at is not None:
            if t_s < at - _STAMP_TOL_S <= t_s + self._config.offboard_timeout_s:
                self._pending = [(a, q) for a, q in self._pending if abs(a - at) > _STAMP_TOL_S]
                self._pending.append((at, sp))
                self._pending.sort(key=lambda e: e[0])
                del self._pending[_MAX_PENDING:]  # full: the furthest ahead waits no more
                self._setpoint_t = self._heard(t_s)  # the stream is alive (offboard loss failsafe)
                if self._mode is FlightMode.HOLD:
                    return Reply(CommandResult.DENIED, _REMEMBERED)
                return Reply(CommandResult.ACCEPTED, f"applied at t = {at:.3f} s")
            if at > t_s + self._config.offboard_timeout_s:  # the sender's clock is not ours: nothing to plan on
                return self._deny(t_s, f"setpoint rejected: stamped {at - t_s:.3f} s ahead (more than "
                                       f"COM_OF_LOSS_T = {self._config.offboard_timeout_s:g} s)",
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
            self._setpoint, self._setpoint_t = sp, self._heard(t_s)
            return Reply(CommandResult.ACCEPTED)
        self._setpoint, self._setpoint_t = sp, self._heard(t_s)  # HOLD: remembered so OFFBOARD can be entered
        return Reply(CommandResult.DENIED, _REMEMBERED)

    def lockstep_due(self) -> float | None:
        """Lockstep (``timed_setpoints`` = 2): the simulated time of the next timed setpoint of a
        regular stream (last stamp + the last stamp period) while none for it is waiting, in
        OFFBOARD; the vehicle process does not step past it until that setpoint is in (for a
        bounded wall time, then :meth:`skip_lockstep`). None: nothing to wait for. So a live
        controller's setpoint acts at its stamp however long its solve took, as PX4 SITL's
        lockstep keeps the simulator and the autopilot in step; real time then runs slower."""
        if self._config.timed_setpoints != 2 or self._mode is not FlightMode.OFFBOARD or not self._armed:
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
            self._setpoint_t = received if received is not None else self._heard(t_s)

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
        if s.p_enu_m[2] >= target[2] - self._config.takeoff_done_tolerance_m:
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
            if t_s - self._touchdown_t >= self._config.land_disarm_delay_s:
                self._disarm("Landing complete: disarmed")
                return np.zeros(4)
            return self._idle()
        self._touchdown_t = None
        self._landed = LandedState.LANDING
        target = np.array([self._land_xy_enu_m[0], self._land_xy_enu_m[1], s.p_enu_m[2]])
        return self._fly_to(t_s, s, rotor, target, -self._config.land_speed_m_s)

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

    def _next_wake(self) -> float:
        """:attr:`wake_s` after an update (each case mirrors a branch of _update)."""
        if not self._armed:
            return math.inf  # disarmed: only ground contact changes anything (the caller watches it)
        if self._mode is FlightMode.TAKEOFF:
            return -math.inf  # the climb ends at an altitude, not at a time
        c = self._config
        due = [at for at, _ in self._pending[:1]]  # in stamp order: the first one
        if self._mode is FlightMode.OFFBOARD and self._setpoint_t is not None:
            due.append(self._setpoint_t + c.offboard_timeout_s + self.deaf_s)
        if self._gcs_t is not None and not self._gcs_lost_latched and self._landed is not LandedState.ON_GROUND:
            due.append(self._gcs_t + c.gcs_timeout_s + self.deaf_s)
        ground = self._ground_since_t  # not None while on the ground
        p4 = True
        if self._mode is FlightMode.LAND:
            if self._on_ground:
                if self._touchdown_t is None:
                    return -math.inf
                due.append(self._touchdown_t + c.land_disarm_delay_s)
                p4 = False  # idling on the ground
        elif self._mode is FlightMode.HOLD:
            if self._landed is LandedState.ON_GROUND:
                if not self._on_ground:
                    return -math.inf
                p4 = False  # idling on the ground
            elif ground is not None:
                due.append(ground + _LANDED_AFTER_S)
        else:  # OFFBOARD
            if self._landed is LandedState.ON_GROUND and not self._on_ground:
                return -math.inf
            if self._landed is not LandedState.ON_GROUND and ground is not None:
                due.append(ground + _LANDED_AFTER_S)
            p4 = not isinstance(self._setpoint, RotorSetpoint)
        if p4:
            if self._next_solve_t is None:
                return -math.inf
            due.append(self._next_solve_t)
        return min(due, default=math.inf) - _WAKE_EARLY_S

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
            age = self._heard(t_s) - self._setpoint_t if self._setpoint_t is not None else math.inf
            log.warning("t = %.3f s: no offboard setpoint for %.3f s (COM_OF_LOSS_T %g s)", t_s, age,
                        self._config.offboard_timeout_s)
            # STATUSTEXT carries 50 characters
            self._enter(FlightMode.HOLD, f"Failsafe: offboard setpoints lost {age:.2f} s: HOLD",
                        severity=Severity.CRITICAL, failsafe=Failsafe.OFFBOARD_LOST)
        flying = self._landed is not LandedState.ON_GROUND
        if (self._gcs_t is not None and not self._gcs_lost_latched and flying
                and self._heard(t_s) - self._gcs_t > self._config.gcs_timeout_s):
            self._gcs_lost_latched = True
            msg = f"Failsafe: no GCS heartbeat for {self._config.gcs_timeout_s:g} s: LAND"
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
            self._offboard_stopped()
        self._mode = mode
        self._failsafe = failsafe
        if mode in (FlightMode.HOLD, FlightMode.OFFBOARD) and self._landed in (LandedState.TAKING_OFF,
                                                                                LandedState.LANDING):
            self._landed = LandedState.IN_AIR  # an interrupted takeoff or landing: flying now
        self._event(severity, text)

    def _disarm(self, text: str) -> None:
        self._offboard_stopped()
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
        return np.full(4, min(max(self._config.idle_omega_rad_s, self.params.omega_min_rad_s),
                              self.params.omega_max_rad_s))

    def _ground_for(self, t_s: float) -> float:
        return 0.0 if self._ground_since_t is None else t_s - self._ground_since_t

    def _setpoint_recent(self, t_s: float) -> bool:
        return self._setpoint_t is not None and self._heard(t_s) - self._setpoint_t <= self._config.offboard_timeout_s

    def _heard(self, t_s: float) -> float:
        """``t_s`` on the clock the failsafe timers count: simulated time less the deaf time."""
        return t_s - self.deaf_s

    def _offboard_stopped(self) -> None:
        """Offboard control stopped (OFFBOARD left, a failsafe, disarmed): timed setpoints and
        lockstep off, so a controller that died does not leave the vehicle waiting for it."""
        if self._config.timed_setpoints:
            self._config = replace(self._config, timed_setpoints=0)
            self._pending = []
            self._event(Severity.INFO, "COM_OF_TIMED reset to 0: offboard control stopped")

    def _event(self, severity: Severity, text: str) -> None:
        # as a PX4 console shows them: warnings and worse at WARNING, the rest at INFO
        log.log(logging.WARNING if severity <= Severity.WARNING else logging.INFO, "%s: %s", severity.name, text)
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

