"""Where the vehicles of a swarm start: the paper's examples, a grid, or a TOML file.

A scenario's starts (``VehicleStart`` per vehicle) are all ``mavswarm sitl`` needs; a whole
:class:`Scenario` adds the leader's reference and the formation (``mavswarm simulate`` and
the formation service fly it).

Initial positions come from the paper, section 5 (with the errata's reading of
Example Two: the leader's state is the 12-state ``[4, 0, ..., 0]``). Agent 1 is the
leader; agents 2 and 3 are the followers (the graph's numbering, not the figures').

A starts file lists one table per vehicle::

    [[vehicle]]
    sysid = 1
    position = [2.0, 0.0, 0.0]   # ENU, metres, z >= 0
    yaw_deg = 0.0                # optional, ENU (0 = facing east)
"""

from __future__ import annotations

import enum
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from gcs.control.formation import Formation, FormationEdge, paper_formation, v_formation
from gcs.control.references import (FigureEightReference, HoverReference, LineReference, Reference,
                                    SpiralReference, WaypointReference)
from sitl.ports import MAX_SYSID

__all__ = [
    "VehicleStart",
    "ScenarioName",
    "scenario_starts",
    "grid_starts",
    "load_starts_toml",
    "resolve_starts",
    "Scenario",
    "builtin_scenario",
    "load_scenario",
    "resolve_scenario",
]


@dataclass(frozen=True)
class VehicleStart:
    """One vehicle's system id and resting pose at simulated t = 0 (ENU, metres, radians)."""

    sysid: int
    p_enu_m: tuple[float, float, float]
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.sysid, bool) or not isinstance(self.sysid, int) \
                or not 1 <= self.sysid <= MAX_SYSID:
            raise ValueError(f"sysid must be an integer in 1..{MAX_SYSID}, got {self.sysid!r}")
        try:
            p = tuple(float(v) for v in self.p_enu_m)
        except (TypeError, ValueError):
            raise ValueError(f"p_enu_m must be 3 numbers, got {self.p_enu_m!r}") from None
        if len(p) != 3 or not all(math.isfinite(v) for v in p):
            raise ValueError(f"p_enu_m must be 3 finite numbers, got {self.p_enu_m!r}")
        if p[2] < 0.0:
            raise ValueError(f"vehicle {self.sysid} starts below the ground: z = {p[2]} m < 0")
        if not isinstance(self.yaw_rad, (int, float)) or not math.isfinite(self.yaw_rad):
            raise ValueError(f"yaw_rad must be a finite number, got {self.yaw_rad!r}")
        object.__setattr__(self, "p_enu_m", p)
        object.__setattr__(self, "yaw_rad", float(self.yaw_rad))


class ScenarioName(enum.Enum):
    """The built-in scenarios: the paper's Example One (line) and Example Two (spiral)."""

    LINE = "line"
    SPIRAL = "spiral"


_STARTS: Mapping[ScenarioName, tuple[VehicleStart, ...]] = {
    ScenarioName.LINE: (
        VehicleStart(1, (2.0, 0.0, 0.0)),
        VehicleStart(2, (1.0, 0.0, 0.0)),
        VehicleStart(3, (3.0, 0.0, 0.0)),
    ),
    ScenarioName.SPIRAL: (
        VehicleStart(1, (4.0, 0.0, 0.0)),
        VehicleStart(2, (3.0, 0.0, 0.0)),
        VehicleStart(3, (4.5, 0.0, 0.0)),
    ),
}


def scenario_starts(name: ScenarioName) -> tuple[VehicleStart, ...]:
    """Initial positions of a built-in scenario, leader (sysid 1) first."""
    return _STARTS[ScenarioName(name)]


def grid_starts(n_vehicles: int, spacing_m: float) -> tuple[VehicleStart, ...]:
    """``n_vehicles`` on the ground on a square grid (rows along +y), sysids 1..n.

    Used when no scenario gives positions, so that vehicles never start inside each other.
    """
    if isinstance(n_vehicles, bool) or not isinstance(n_vehicles, int) \
            or not 1 <= n_vehicles <= MAX_SYSID:
        raise ValueError(f"number of vehicles must be in 1..{MAX_SYSID}, got {n_vehicles!r}")
    if not math.isfinite(spacing_m) or spacing_m <= 0.0:
        raise ValueError(f"grid spacing must be a finite number > 0 m, got {spacing_m!r}")
    cols = math.ceil(math.sqrt(n_vehicles))
    return tuple(
        VehicleStart(i + 1, ((i % cols) * spacing_m, (i // cols) * spacing_m, 0.0))
        for i in range(n_vehicles))


_VEHICLE_KEYS = frozenset({"sysid", "position", "yaw_deg"})
# A starts file may be a whole scenario file (see load_scenario); `sitl` reads only the starts.
_SCENARIO_KEYS = frozenset({"vehicle", "name", "duration_s", "reference", "edge"})


def _start_from_table(table: Any, where: str) -> VehicleStart:
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a [[vehicle]] table, got {type(table).__name__}")
    unknown = sorted(set(table) - _VEHICLE_KEYS)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(_VEHICLE_KEYS)}")
    for key in ("sysid", "position"):
        if key not in table:
            raise ValueError(f"{where}: missing key {key!r}")
    sysid = table["sysid"]
    if isinstance(sysid, bool) or not isinstance(sysid, int):
        raise ValueError(f"{where}: sysid must be an integer, got {sysid!r}")
    position = table["position"]
    if not isinstance(position, list) or len(position) != 3 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in position):
        raise ValueError(f"{where}: position must be [x, y, z] (3 numbers, m, ENU), got {position!r}")
    yaw_deg = table.get("yaw_deg", 0.0)
    if isinstance(yaw_deg, bool) or not isinstance(yaw_deg, (int, float)):
        raise ValueError(f"{where}: yaw_deg must be a number, got {yaw_deg!r}")
    try:
        return VehicleStart(sysid, tuple(position), math.radians(yaw_deg))
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def load_starts_toml(path: str | Path) -> tuple[VehicleStart, ...]:
    """Read vehicle starts from a TOML file (format in the module docstring), sorted by sysid.

    Every problem (missing file, TOML syntax, missing or unknown keys, bad numbers,
    duplicate system ids) is a ``ValueError`` that names the file and the vehicle.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read starts file {str(path)!r}: {exc.strerror or exc}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    unknown = sorted(set(doc) - _SCENARIO_KEYS)
    if unknown:
        raise ValueError(f"{path}: unknown top-level key(s) {unknown}; allowed: {sorted(_SCENARIO_KEYS)}")
    tables = doc.get("vehicle")
    if not isinstance(tables, list) or not tables:
        raise ValueError(f"{path}: no vehicles: expected at least one [[vehicle]] table")
    starts = [_start_from_table(t, f"{path}: vehicle #{i + 1}") for i, t in enumerate(tables)]
    seen: dict[int, int] = {}
    for i, s in enumerate(starts):
        if s.sysid in seen:
            raise ValueError(f"{path}: vehicle #{i + 1} repeats sysid {s.sysid} "
                             f"(already used by vehicle #{seen[s.sysid] + 1})")
        seen[s.sysid] = i
    return tuple(sorted(starts, key=lambda s: s.sysid))


def resolve_starts(scenario: str | None, n_vehicles: int | None,
                   spacing_m: float, default_n: int = 3) -> tuple[VehicleStart, ...]:
    """The starts ``mavswarm sitl`` uses: a scenario name, a ``.toml`` file, or a grid.

    With a scenario, ``n_vehicles`` (if given) must match the number it defines: silently
    dropping or inventing vehicles would run a different experiment than the one asked for.
    """
    if scenario is None:
        return grid_starts(default_n if n_vehicles is None else n_vehicles, spacing_m)
    names = [s.value for s in ScenarioName]
    if scenario in names:
        starts = scenario_starts(ScenarioName(scenario))
    elif scenario.endswith(".toml") or Path(scenario).exists():
        starts = load_starts_toml(scenario)
    else:
        raise ValueError(f"unknown scenario {scenario!r}: expected one of {names} or a .toml file")
    if n_vehicles is not None and n_vehicles != len(starts):
        raise ValueError(f"scenario {scenario!r} defines {len(starts)} vehicles, "
                         f"but --vehicles {n_vehicles} was given")
    return starts


# --- whole scenarios: reference, formation, starts ------------------------------------------

_REFERENCE_KINDS = {
    "line": LineReference, "spiral": SpiralReference, "hover": HoverReference,
    "figure8": FigureEightReference, "waypoints": WaypointReference,
}
_EDGE_KEYS = frozenset({"follower", "neighbour", "offset"})


@dataclass(frozen=True)
class Scenario:
    """Everything one formation flight needs, as data: where the vehicles start, what the
    leader tracks, and the followers' offsets (``p_i = p_j + d_ij``, ERRATA.md)."""

    name: str
    reference: Reference
    formation: Formation
    starts: tuple[VehicleStart, ...]
    duration_s: float = 30.0

    def __post_init__(self) -> None:
        if not isinstance(self.reference, Reference):
            raise ValueError(f"scenario {self.name!r}: reference must be a Reference")
        if not (isinstance(self.duration_s, (int, float)) and math.isfinite(self.duration_s)
                and self.duration_s > 0.0):
            raise ValueError(f"scenario {self.name!r}: duration_s must be > 0, got {self.duration_s!r}")
        ids = sorted(s.sysid for s in self.starts)
        if len(set(ids)) != len(ids):
            raise ValueError(f"scenario {self.name!r}: repeated sysids among the starts {ids}")
        if ids != sorted(self.formation.agents):
            raise ValueError(f"scenario {self.name!r}: starts {ids} and formation agents "
                             f"{sorted(self.formation.agents)} differ")
        object.__setattr__(self, "starts", tuple(sorted(self.starts, key=lambda s: s.sysid)))

    @property
    def leader(self) -> int:
        return self.formation.leader

    def start_of(self, sysid: int) -> VehicleStart:
        return next(s for s in self.starts if s.sysid == sysid)

    def with_followers(self, n_followers: int, spacing_m: float = 2.0, cross_links: bool = False) -> "Scenario":
        """The same reference with ``n_followers`` followers in a V (:func:`v_formation`):
        each follower keeps its offset from the follower ahead of it on its arm (follower-
        follower edges), starting on the ground behind the leader on a grid ``spacing_m`` apart.

        ``cross_links`` adds mutual edges between the two followers of each rank. Measured
        (spiral, 60 s, P2): without them every follower forms within 30 s; with them the far
        followers keep oscillating (errors 0.1-0.25 m at 60 s): each edge adds one sample of
        delay to a loop that now closes on itself, and the attitude loop's lag does the rest.
        """
        formation = v_formation(n_followers, spacing_m=spacing_m, cross_links=cross_links, leader=self.leader)
        lead = self.start_of(self.leader)
        cols = math.ceil(math.sqrt(n_followers))
        starts = [lead]
        for k, sysid in enumerate(formation.followers):
            row, col = divmod(k, cols)
            starts.append(VehicleStart(sysid, (lead.p_enu_m[0] + (col - (cols - 1) / 2) * spacing_m,
                                               lead.p_enu_m[1] - (row + 1) * spacing_m, 0.0)))
        return Scenario(f"{self.name}-{n_followers}f", self.reference, formation, tuple(starts),
                        self.duration_s)


def builtin_scenario(name: ScenarioName | str) -> Scenario:
    """The paper's Example One (``line``, eq. (27)) and Example Two (``spiral``, eq. (28))."""
    which = ScenarioName(name)
    ref: Reference = LineReference() if which is ScenarioName.LINE else SpiralReference()
    return Scenario(which.value, ref, paper_formation(), scenario_starts(which), 30.0 if which is ScenarioName.LINE else 40.0)


def _reference_from_table(table: Any, where: str) -> Reference:
    if not isinstance(table, dict) or "kind" not in table:
        raise ValueError(f"{where}: [reference] needs kind = one of {sorted(_REFERENCE_KINDS)}")
    kind = table["kind"]
    cls = _REFERENCE_KINDS.get(kind)
    if cls is None:
        raise ValueError(f"{where}: unknown reference kind {kind!r}; expected one of {sorted(_REFERENCE_KINDS)}")
    fields = {k: v for k, v in table.items() if k != "kind"}
    allowed = set(cls.__dataclass_fields__)
    unknown = sorted(set(fields) - allowed)
    if unknown:
        raise ValueError(f"{where}: reference {kind!r} has no field(s) {unknown}; allowed: {sorted(allowed)}")
    for k, v in fields.items():
        if isinstance(v, list):
            fields[k] = tuple(tuple(e) if isinstance(e, list) else e for e in v)
    try:
        return cls(**fields)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: bad reference {kind!r}: {exc}") from None


def _edges_from_tables(tables: Any, where: str) -> tuple[FormationEdge, ...]:
    if not isinstance(tables, list) or not tables:
        raise ValueError(f"{where}: expected [[edge]] tables (follower, neighbour, offset)")
    edges = []
    for i, t in enumerate(tables):
        w = f"{where}: edge #{i + 1}"
        if not isinstance(t, dict) or set(t) != _EDGE_KEYS:
            raise ValueError(f"{w}: needs exactly the keys {sorted(_EDGE_KEYS)}")
        try:
            edges.append(FormationEdge(t["follower"], t["neighbour"], tuple(t["offset"])))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{w}: {exc}") from None
    return tuple(edges)


def load_scenario(path: str | Path) -> Scenario:
    """A whole scenario from TOML: [[vehicle]] starts (as for ``mavswarm sitl``) plus::

        name = "my-swarm"          # optional (default: the file name)
        duration_s = 30.0          # optional
        [reference]
        kind = "spiral"            # line | spiral | hover | figure8 | waypoints
        radius_m = 6.0             # any field of that reference (see gcs.control.references)
        [[edge]]
        follower = 2               # follower i keeps p_i = p_j + offset
        neighbour = 1              # j (1 = the leader)
        offset = [2.0, 0.0, 2.0]   # d_ij, m, ENU

    Every problem is a ValueError naming the file and the entry.
    """
    path = Path(path)
    starts = load_starts_toml(path)
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    where = str(path)
    if "reference" not in doc:
        raise ValueError(f"{where}: a scenario needs a [reference] table")
    reference = _reference_from_table(doc["reference"], where)
    edges = _edges_from_tables(doc.get("edge"), where)
    try:
        formation = Formation(agents=tuple(s.sysid for s in starts), edges=edges)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    name = doc.get("name", path.stem)
    duration = doc.get("duration_s", 30.0)
    if not isinstance(name, str) or isinstance(duration, bool) or not isinstance(duration, (int, float)):
        raise ValueError(f"{where}: name must be a string and duration_s a number")
    try:
        return Scenario(name, reference, formation, starts, float(duration))
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def resolve_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a scenario file."""
    names = [s.value for s in ScenarioName]
    if name_or_path in names:
        return builtin_scenario(name_or_path)
    if name_or_path.endswith(".toml") or Path(name_or_path).exists():
        return load_scenario(name_or_path)
    raise ValueError(f"unknown scenario {name_or_path!r}: expected one of {names} or a .toml file")
