"""A scenario file's ``[[fault]]`` tables -> a :class:`gcs.faults.FaultPlan` (docs/faults.md)::

    [[fault]]                  # kill (SIGKILL) or stop (SIGSTOP, SIGCONT after duration_s)
    kind = "kill"              # kill | stop | loss | partition
    target = "vehicle"         # agent | vehicle | service
    sysid = 3                  # the agent or vehicle (not for the service)
    t_s = 12.0                 # scenario time (run.csv's t_s)

    [[fault]]
    kind = "loss"              # a loss window
    t_s = 5.0
    duration_s = 3.0
    loss = 0.5                 # a fraction: 0.5 = 50 %
    delay_ms = 50.0            # optional, simulated ms, each direction
    jitter_ms = 20.0           # optional, +-
    links = "both"             # mavlink | neighbour | both (default)
    agents = [2, 3]            # optional: only the links that touch these agents

    [[fault]]
    kind = "partition"
    t_s = 5.0
    duration_s = 3.0
    groups = [[1, 2], [3]]     # agents in different groups hear nothing of each other

Every problem is one ValueError naming the entry (``fault #k``); the caller prefixes the file.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from typing import Any

from gcs.faults import FaultKind, FaultPlan, FaultTarget, ProcessFault
from gcs.links.impair import FaultSchedule, Impairment, LossWindow, Partition

__all__ = ["parse_faults", "schedule_with_flags"]

_KEYS = {
    FaultKind.KILL: ({"kind", "target", "t_s"}, {"sysid"}),
    FaultKind.STOP: ({"kind", "target", "t_s", "duration_s"}, {"sysid"}),
    FaultKind.LOSS: ({"kind", "t_s", "duration_s", "loss"}, {"delay_ms", "jitter_ms", "links", "agents"}),
    FaultKind.PARTITION: ({"kind", "t_s", "duration_s", "groups"}, set()),
}
_LINKS = {"mavlink": (True, False), "neighbour": (False, True), "both": (True, True)}


def _number(t: dict, key: str, where: str, default: float | None = None) -> float:
    v = t.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{where}: {key} must be a finite number, got {v!r}")
    return float(v)


def _agent(v: Any, agents: Collection[int], where: str, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v not in agents:
        raise ValueError(f"{where}: {what} {v!r} is not an agent of the scenario (agents {sorted(agents)})")
    return v


def _one(t: Any, where: str, agents: Collection[int], duration_s: float) -> ProcessFault | LossWindow | Partition:
    if not isinstance(t, dict):
        raise ValueError(f"{where}: expected a [[fault]] table")
    try:
        kind = FaultKind(t.get("kind"))
    except ValueError:
        raise ValueError(f"{where}: kind must be one of {[k.value for k in FaultKind]}, got {t.get('kind')!r}") \
            from None
    need, may = _KEYS[kind]
    missing, unknown = sorted(need - set(t)), sorted(set(t) - need - may)
    if missing or unknown:
        raise ValueError(f"{where}: a {kind.value} fault needs {sorted(need)}"
                         + (f" and may have {sorted(may)}" if may else "")
                         + (f"; missing {missing}" if missing else "") + (f"; unknown {unknown}" if unknown else ""))
    t_s = _number(t, "t_s", where)
    if not 0.0 <= t_s < duration_s:
        raise ValueError(f"{where}: t_s = {t_s:g} s is not within the scenario's duration (0..{duration_s:g} s)")
    dur = _number(t, "duration_s", where) if "duration_s" in t else None
    if dur is not None and dur <= 0.0:
        raise ValueError(f"{where}: duration_s must be > 0, got {dur:g}")
    try:
        if kind in (FaultKind.KILL, FaultKind.STOP):
            try:
                target = FaultTarget(t["target"])
            except ValueError:
                raise ValueError(f"target must be one of {[x.value for x in FaultTarget]}, got {t['target']!r}") \
                    from None
            if target is FaultTarget.SERVICE:
                if "sysid" in t:
                    raise ValueError("a service fault names no sysid")
                sysid = None
            else:
                if "sysid" not in t:
                    raise ValueError(f"a{'n' if target is FaultTarget.AGENT else ''} {target.value} fault needs sysid")
                sysid = _agent(t["sysid"], agents, where, "sysid")
            return ProcessFault(kind, target, t_s, sysid, dur)
        assert dur is not None
        if kind is FaultKind.LOSS:
            links = t.get("links", "both")
            if links not in _LINKS:
                raise ValueError(f"links must be one of {sorted(_LINKS)}, got {links!r}")
            ids = t.get("agents", [])
            if not isinstance(ids, list):
                raise ValueError(f"agents must be a list of sysids, got {ids!r}")
            imp = Impairment(_number(t, "loss", where), _number(t, "delay_ms", where, 0.0) / 1e3,
                             _number(t, "jitter_ms", where, 0.0) / 1e3)
            mav, nb = _LINKS[links]
            return LossWindow(t_s, t_s + dur, imp, frozenset(_agent(a, agents, where, "agent") for a in ids), mav, nb)
        groups = t["groups"]
        if not isinstance(groups, list) or not all(isinstance(g, list) and g for g in groups):
            raise ValueError(f"groups must be a list of lists of agents, got {groups!r}")
        return Partition(t_s, t_s + dur, tuple(frozenset(_agent(a, agents, where, "agent") for a in g)
                                               for g in groups))
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(where) else f"{where}: {msg}") from None


def parse_faults(tables: Any, agents: Collection[int], duration_s: float) -> FaultPlan:
    """The ``[[fault]]`` tables of a scenario with these agents and duration."""
    if tables is None:
        return FaultPlan()
    if not isinstance(tables, list):
        raise ValueError("fault: expected [[fault]] tables")
    process: list[ProcessFault] = []
    windows: list[LossWindow] = []
    partitions: list[Partition] = []
    for k, t in enumerate(tables):
        f = _one(t, f"fault #{k + 1}", agents, duration_s)
        if isinstance(f, ProcessFault):
            process.append(f)
        elif isinstance(f, LossWindow):
            windows.append(f)
        else:
            partitions.append(f)
    return FaultPlan(tuple(process), FaultSchedule(windows=tuple(windows), partitions=tuple(partitions)))


def schedule_with_flags(args: Any, schedule: FaultSchedule | None = None) -> FaultSchedule:
    """A scenario's link schedule (windows, partitions) with the command line's base impairments:
    ``--link-loss/-delay-ms/-jitter-ms``, ``--neighbour-loss/-delay-ms/-jitter-ms`` and
    ``--fault-seed`` (absent flags: none). ValueError (one line) on a jitter beyond its delay."""
    def imp(prefix: str) -> Impairment:
        return Impairment(getattr(args, f"{prefix}_loss", 0.0), getattr(args, f"{prefix}_delay_ms", 0.0) / 1e3,
                          getattr(args, f"{prefix}_jitter_ms", 0.0) / 1e3)
    try:
        mav, nb = imp("link"), imp("neighbour")
    except ValueError as exc:
        raise ValueError(f"simulated link faults: {exc}") from None
    return (schedule or FaultSchedule()).with_base(mav, nb, seed=getattr(args, "fault_seed", 0))
