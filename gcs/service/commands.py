"""What the formation service does with a viewer's command: a small, pure state machine.

:func:`decide` takes the service's :class:`Phase`, the command and a :class:`CommandContext`
and returns a :class:`Decision` (accepted or refused, a message, the next phase, the
:class:`Action` the control thread carries out). No I/O and no clock: every rule is a unit
test. The phases and the rules: docs/architecture.md, "Phases and commands".
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gcs.control.formation import Formation
from gcs.control.info import InfoPattern
from gcs.control.references import Reference
from gcs.links.wire.command import Command, CommandCode, ReplyStatus
from gcs.service.arena import Arena
from vehicles.param_table import MAX_SPEEDUP  # the vehicles' SIM_SPEEDUP bound, defined once

__all__ = ["Phase", "ActionKind", "Action", "CommandContext", "Decision", "decide", "MIN_SLOT_GAP_M",
           "ScenarioResolver", "MAX_SPEEDUP"]

MIN_SLOT_GAP_M = 0.5  # a new slot closer than this to another agent's slot is refused


class Phase(enum.Enum):
    IDLE = "idle"
    ARMED = "armed"
    RUNNING = "running"
    HELD = "held"
    FINISHED = "finished"
    LANDING = "landing"


class ActionKind(enum.Enum):
    ARM = "arm"
    TAKEOFF = "takeoff"
    START = "start"
    HOLD = "hold"
    RESUME = "resume"
    LAND = "land"
    DISARM = "disarm"
    SET_INFO = "set_info"
    SET_FORMATION = "set_formation"
    SET_SCENARIO = "set_scenario"
    SET_SPEEDUP = "set_speedup"


# name -> (reference, formation[, duration_s]) or an object with .reference, .formation
# (and optionally .duration_s), e.g. sitl.scenarios.Scenario; raises ValueError if unknown
ScenarioResolver = Callable[[str], Any]


@dataclass(frozen=True)
class Action:
    kind: ActionKind
    altitude_m: float | None = None
    info: InfoPattern | None = None
    formation: Formation | None = None
    reference: Any = None  # a gcs.control.references.Reference (SET_SCENARIO)
    scenario: str | None = None
    duration_s: float | None = None
    from_step: int | None = None  # SET_INFO while RUNNING: the first step flown with it (None: at once)
    speedup: float | None = None  # SET_SPEEDUP: the new sim seconds per wall second


@dataclass(frozen=True)
class CommandContext:
    """What the rules need to know besides the phase."""

    formation: Formation
    info: InfoPattern
    leader_z_m: float  # the leader's height now (ENU), for the below-ground check
    all_on_ground: bool = True
    followers_here: tuple[int, ...] = field(default=())  # followers this service flies (all if empty)
    resolve: ScenarioResolver | None = None  # SET_SCENARIO's name lookup (None: not configured)
    switch_at: tuple[int, float] | None = None  # RUNNING: (step, its vehicle sim time s) a switch can start at
    agents_here: tuple[int, ...] = field(default=())  # agents (leader too) this service flies (all if empty)
    arena: Arena | None = None  # the scenario's box: slots and TAKEOFF stay inside (None: unbounded)


@dataclass(frozen=True)
class Decision:
    status: ReplyStatus
    message: str
    phase: Phase
    action: Action | None = None

    @property
    def accepted(self) -> bool:
        return self.status is ReplyStatus.ACCEPTED


def _refuse(phase: Phase, why: str) -> Decision:
    return Decision(ReplyStatus.REFUSED, why, phase)


def _accept(phase: Phase, msg: str, action: Action | None) -> Decision:
    return Decision(ReplyStatus.ACCEPTED, msg, phase, action)


_WHEN = {  # code -> phases in which it is accepted
    CommandCode.ARM_ALL: {Phase.IDLE, Phase.ARMED},
    CommandCode.TAKEOFF: {Phase.ARMED},
    # from FINISHED, HELD or (touched down) LANDING: the scenario again from its t = 0 (:func:`_start`)
    CommandCode.START: {Phase.IDLE, Phase.ARMED, Phase.HELD, Phase.FINISHED, Phase.LANDING},
    CommandCode.HOLD: {Phase.RUNNING},
    CommandCode.RESUME: {Phase.HELD},
    CommandCode.LAND: {Phase.ARMED, Phase.RUNNING, Phase.HELD, Phase.FINISHED},
    CommandCode.DISARM: {Phase.ARMED, Phase.FINISHED, Phase.LANDING, Phase.IDLE},
    CommandCode.SET_INFO_PATTERN: {Phase.IDLE, Phase.ARMED, Phase.RUNNING, Phase.HELD, Phase.FINISHED},
    CommandCode.SET_OFFSET: {Phase.IDLE, Phase.ARMED, Phase.RUNNING, Phase.HELD, Phase.FINISHED},
    CommandCode.SET_SCENARIO: {Phase.IDLE, Phase.ARMED, Phase.HELD, Phase.FINISHED, Phase.LANDING},
}


def decide(phase: Phase, cmd: Command, ctx: CommandContext) -> Decision:
    """Accept or refuse ``cmd`` in ``phase``; never raises on a well-formed command."""
    code = cmd.code
    if code is CommandCode.SET_SPEEDUP:
        return _set_speedup(phase, cmd, ctx)
    if code is CommandCode.SET_SCENARIO and phase is Phase.RUNNING:
        return _refuse(phase, "SET_SCENARIO refused while RUNNING: HOLD first, then SET_SCENARIO and RESUME")
    allowed = _WHEN.get(code)
    if allowed is None:
        return _refuse(phase, f"unsupported command {code.name}")
    if phase not in allowed:
        return _refuse(phase, f"{code.name} refused in phase {phase.name} (allowed in "
                              f"{', '.join(sorted(p.name for p in allowed))})")
    if code is CommandCode.ARM_ALL:
        return _accept(Phase.ARMED, "arming every vehicle", Action(ActionKind.ARM))
    if code is CommandCode.TAKEOFF:
        if ctx.arena is not None and cmd.altitude_m is not None and cmd.altitude_m > ctx.arena.ceiling_m:
            return _refuse(phase, f"TAKEOFF refused: {cmd.altitude_m:g} m is above the arena's ceiling "
                                  f"{ctx.arena.ceiling_m:.1f} m")
        return _accept(Phase.ARMED, f"takeoff to {cmd.altitude_m:g} m", Action(ActionKind.TAKEOFF,
                                                                               altitude_m=cmd.altitude_m))
    if code is CommandCode.START:
        return _start(phase, ctx)
    if code is CommandCode.HOLD:
        return _accept(Phase.HELD, "holding every vehicle; RESUME continues the scenario",
                       Action(ActionKind.HOLD))
    if code is CommandCode.RESUME:
        return _accept(Phase.RUNNING, "resuming the scenario", Action(ActionKind.RESUME))
    if code is CommandCode.LAND:
        return _accept(Phase.LANDING, "landing every vehicle", Action(ActionKind.LAND))
    if code is CommandCode.DISARM:
        if not ctx.all_on_ground:
            return _refuse(phase, "DISARM refused: a vehicle is in the air (LAND first)")
        return _accept(Phase.IDLE, "disarming every vehicle", Action(ActionKind.DISARM))
    if code is CommandCode.SET_INFO_PATTERN:
        return _set_info(phase, cmd, ctx)
    if code is CommandCode.SET_SCENARIO:
        return _set_scenario(phase, cmd, ctx)
    return _set_offset(phase, cmd, ctx)


def _start(phase: Phase, ctx: CommandContext) -> Decision:
    """A run from the scenario's t = 0 (step counter, agents and failsafes fresh): the first
    one, or again after a run ended, was paused or landed. From the ground it arms and takes
    off as the first run did; in the air it flies on from where the vehicles are."""
    if phase is Phase.LANDING and not ctx.all_on_ground:
        return _refuse(phase, "START refused while LANDING: a vehicle is still in the air "
                              "(wait for touchdown, then START)")
    f = ctx.formation
    if phase is not Phase.IDLE and phase is not Phase.ARMED and ctx.agents_here \
            and set(ctx.agents_here) != set(f.agents):
        return _refuse(phase, f"START refused in phase {phase.name}: this process flies agents "
                              f"{sorted(ctx.agents_here)} of {sorted(f.agents)}; the others' processes "
                              f"would not start again (restart the swarm)")
    again = phase in (Phase.HELD, Phase.FINISHED, Phase.LANDING)
    where = "from the ground" if ctx.all_on_ground else "from where the vehicles are"
    msg = (f"starting the scenario again from its t = 0, {where}" if again
           else f"starting the formation run, {where}")
    return _accept(Phase.RUNNING, msg, Action(ActionKind.START))


def _set_info(phase: Phase, cmd: Command, ctx: CommandContext) -> Decision:
    """P2 <-> P3; while RUNNING only for a process flying every follower, from a named step."""
    info = cmd.info
    if info is None:
        return _refuse(phase, "SET_INFO_PATTERN without a pattern")
    name = f"information pattern {info.value} ({info.problem})"
    if phase is not Phase.RUNNING:
        return _accept(phase, f"{name} from the next run step", Action(ActionKind.SET_INFO, info=info))
    f = ctx.formation
    if ctx.followers_here and set(ctx.followers_here) != set(f.followers):
        return _refuse(phase, f"SET_INFO_PATTERN refused while RUNNING: this process flies followers "
                              f"{sorted(ctx.followers_here)} of {list(f.followers)}; the others' processes "
                              f"would keep the old pattern (HOLD, then switch every process)")
    if ctx.switch_at is None:
        return _refuse(phase, "SET_INFO_PATTERN refused: the run has no next step yet (try again)")
    k, t_s = ctx.switch_at
    return _accept(phase, f"{name} from step {k} (vehicle sim time {t_s:.3f} s): every agent publishes "
                          f"{'StateFull' if info is InfoPattern.FULL else 'StateLimited'} from then on",
                   Action(ActionKind.SET_INFO, info=info, from_step=k))


def _set_speedup(phase: Phase, cmd: Command, ctx: CommandContext) -> Decision:
    """Every vehicle's clock factor, in any phase, only when this process flies the whole swarm."""
    s = cmd.speedup
    if s is None or not (math.isfinite(s) and 0.0 < s <= MAX_SPEEDUP):
        return _refuse(phase, f"SET_SPEEDUP refused: the speed-up must be in (0, {MAX_SPEEDUP:g}], got {s!r}")
    f = ctx.formation
    if ctx.agents_here and set(ctx.agents_here) != set(f.agents):
        return _refuse(phase, f"SET_SPEEDUP refused: this process flies agents {sorted(ctx.agents_here)} of "
                              f"{sorted(f.agents)}; the others' processes would keep pacing at the old "
                              f"speed-up (restart the swarm with --speedup)")
    return _accept(phase, f"speed-up {s:g}: every vehicle's SIM_SPEEDUP is set to {s:g} (sim time stays "
                          f"continuous)", Action(ActionKind.SET_SPEEDUP, speedup=float(s)))


def _unpack(found: Any) -> tuple[Any, Formation, float | None]:
    if isinstance(found, tuple) and len(found) in (2, 3):
        return found[0], found[1], (float(found[2]) if len(found) == 3 else None)
    dur = getattr(found, "duration_s", None)
    return found.reference, found.formation, (float(dur) if dur is not None else None)


def _set_scenario(phase: Phase, cmd: Command, ctx: CommandContext) -> Decision:
    """Look the scenario up and accept it only for exactly this swarm's agents and leader."""
    name = cmd.scenario
    if ctx.resolve is None:
        return _refuse(phase, "SET_SCENARIO: this service was started without a scenario resolver "
                              "(restart it with --scenario)")
    f = ctx.formation
    if ctx.followers_here and set(ctx.followers_here) != set(f.followers):
        return _refuse(phase, f"SET_SCENARIO refused: this process flies followers {sorted(ctx.followers_here)} "
                              f"of {list(f.followers)}; the others' processes would keep the old formation")
    try:
        reference, formation, duration_s = _unpack(ctx.resolve(name or ""))
    except (ValueError, AttributeError, TypeError) as e:
        return _refuse(phase, f"SET_SCENARIO refused: {e}")
    if not isinstance(formation, Formation) or not isinstance(reference, Reference):
        return _refuse(phase, f"SET_SCENARIO refused: scenario {name} gave no reference and formation")
    have, want = sorted(formation.agents), sorted(f.agents)
    if have != want:
        return _refuse(phase, f"SET_SCENARIO refused: scenario {name} has agents {have}, this swarm flies {want}")
    if formation.leader != f.leader:
        return _refuse(phase, f"SET_SCENARIO refused: scenario {name}'s leader is {formation.leader}, "
                              f"this swarm's is {f.leader}")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        return _refuse(phase, f"SET_SCENARIO refused: scenario {name} has duration {duration_s} s")
    changed = [f"reference {type(reference).__name__}"]
    moved = [i for i in formation.followers if not np.allclose(formation.slot(i), f.slot(i))]
    changed.append(f"slots of followers {moved} changed" if moved else "slots unchanged")
    if duration_s is not None:
        changed.append(f"duration {duration_s:g} s")
    if phase is Phase.LANDING and not ctx.all_on_ground:
        return _refuse(phase, "SET_SCENARIO refused while LANDING: a vehicle is still in the air "
                              "(wait for touchdown)")
    nxt = {Phase.FINISHED: Phase.HELD, Phase.LANDING: Phase.IDLE}.get(phase, phase)
    go = "RESUME or START" if nxt is Phase.HELD else "START"
    return _accept(nxt, f"scenario {name}: {', '.join(changed)}; {go} flies it from its t = 0 "
                        f"from where the vehicles are",
                   Action(ActionKind.SET_SCENARIO, formation=formation, reference=reference, scenario=name,
                          duration_s=duration_s))


def _set_offset(phase: Phase, cmd: Command, ctx: CommandContext) -> Decision:
    """d_i (slot relative to the leader): refused outside the arena, below ground, within
    MIN_SLOT_GAP_M of another slot, or when the formation's other edges would disagree with it."""
    f, i = ctx.formation, cmd.target_sysid
    d = np.asarray(cmd.offset_enu_m, dtype=float)
    if i not in f.followers:
        return _refuse(phase, f"SET_OFFSET: {i} is not a follower (followers: {list(f.followers)})")
    if ctx.followers_here and i not in ctx.followers_here:
        return _refuse(phase, f"SET_OFFSET: follower {i} is not flown by this service")
    if ctx.arena is not None and (why := ctx.arena.offset_problem(d)) is not None:
        return _refuse(phase, f"SET_OFFSET refused: {why}")
    if not math.isfinite(ctx.leader_z_m):
        return _refuse(phase, "SET_OFFSET refused: the leader's height is not known yet (no telemetry from it); "
                              "retry once the leader reports its position")
    if ctx.leader_z_m + d[2] < 0.0:
        return _refuse(phase, f"SET_OFFSET refused: slot height {ctx.leader_z_m + d[2]:.2f} m "
                              f"(leader at {ctx.leader_z_m:.2f} m + d_z {d[2]:g} m) is below the ground")
    slots: Mapping[int, np.ndarray] = f.slots()
    for a, s in slots.items():
        if a != i and float(np.linalg.norm(d - s)) < MIN_SLOT_GAP_M:
            return _refuse(phase, f"SET_OFFSET refused: slot {d.tolist()} is within {MIN_SLOT_GAP_M} m of "
                                  f"agent {a}'s slot {np.round(s, 3).tolist()}")
    try:
        new = f.with_offsets(i, {j: d - slots[j] for j in f.neighbours(i)})
    except ValueError as e:
        return _refuse(phase, f"SET_OFFSET refused: {e}")
    return _accept(phase, f"follower {i} slot set to {d.tolist()} m (ENU, from the leader)",
                   Action(ActionKind.SET_FORMATION, formation=new))
