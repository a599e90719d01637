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

import dataclasses
import enum
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gcs.control.envelope import reference_problem
from gcs.control.formation import Formation, FormationEdge, formation_from_slots, paper_formation, v_formation
from gcs.control.references import (
    FigureEightReference,
    HoverReference,
    LineReference,
    Reference,
    SpiralReference,
    WaypointReference,
)
from gcs.control.separation import default_d_safe_m
from gcs.control.shapes import FormationShape, shaped_formation
from gcs.faults import NO_FAULTS, FaultPlan
from sitl.ports import MAX_SYSID
from sitl.scenario_checks import check_slot_separation, check_slots, check_start_position
from sitl.scenario_faults import parse_faults
from vehicles.params import PAPER_QUAD, QuadParams

DEFAULT_D_SAFE_M = default_d_safe_m(PAPER_QUAD.arm_m)  # 0.9 m: four arm lengths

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
    "check_reference_flyable",
    "check_slot_separation",
    "check_start_position",
    "read_toml",
    "DEFAULT_D_SAFE_M",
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
        check_start_position(self.sysid, (p[0], p[1], p[2]))
        if not isinstance(self.yaw_rad, (int, float)) or not math.isfinite(self.yaw_rad):
            raise ValueError(f"yaw_rad must be a finite number, got {self.yaw_rad!r}")
        object.__setattr__(self, "p_enu_m", p)
        object.__setattr__(self, "yaw_rad", float(self.yaw_rad))


class ScenarioName(enum.Enum):
    """The built-in scenarios: the paper's Example One (line) and Example Two (spiral), and
    ``swap``: two followers start in each other's slots, so their straight paths cross."""

    LINE = "line"
    SPIRAL = "spiral"
    SWAP = "swap"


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
    ScenarioName.SWAP: (  # in the air, each follower in the other's slot (_SWAP_SLOTS), head-on
        VehicleStart(1, (0.0, 0.0, 2.0)),
        VehicleStart(2, (-3.0, 4.0, 2.0)),
        VehicleStart(3, (3.0, 4.0, 2.0)),
    ),
}
_SWAP_SLOTS = {2: (3.0, 4.0, 0.0), 3: (-3.0, 4.0, 0.0)}  # relative to the leader hovering at (0, 0, 2)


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
_SCENARIO_KEYS = frozenset({"vehicle", "name", "duration_s", "reference", "edge", "d_safe_m", "fault"})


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
    return _starts_of(read_toml(path), path)


def read_toml(path: Path) -> dict[str, Any]:
    """A scenario or starts file's TOML document; ValueError naming the file when it cannot be
    read, is not UTF-8 text (a binary file, say) or is not TOML."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read starts file {str(path)!r}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file (not UTF-8: byte 0x{raw[exc.start]:02x} at offset "
                         f"{exc.start}); a scenario is a TOML text file") from None
    if "\x00" in text:
        raise ValueError(f"{path}: not a text file (a NUL byte at offset {text.index(chr(0))}); "
                         f"a scenario is a TOML text file")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None


def _starts_of(doc: dict[str, Any], path: Path) -> tuple[VehicleStart, ...]:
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
    leader tracks, and the followers' offsets (``p_i = p_j + d_ij``, docs/paper.md)."""

    name: str
    reference: Reference
    formation: Formation
    starts: tuple[VehicleStart, ...]
    duration_s: float = 30.0
    d_safe_m: float = DEFAULT_D_SAFE_M  # the followers' minimum separation; slots must keep it too
    faults: FaultPlan = NO_FAULTS  # the [[fault]] tables (sitl.scenario_faults)

    def __post_init__(self) -> None:
        if not isinstance(self.reference, Reference):
            raise ValueError(f"scenario {self.name!r}: reference must be a Reference")
        if isinstance(self.d_safe_m, bool) or not isinstance(self.d_safe_m, (int, float)) \
                or not (math.isfinite(self.d_safe_m) and self.d_safe_m > 0.0):
            raise ValueError(f"scenario {self.name!r}: d_safe_m must be a number > 0, got {self.d_safe_m!r}")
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
        check_slots(self.formation, self.reference, float(self.duration_s))
        check_slot_separation(self.formation, float(self.d_safe_m))
        if not isinstance(self.faults, FaultPlan):
            raise ValueError(f"scenario {self.name!r}: faults must be a FaultPlan")

    @property
    def leader(self) -> int:
        return self.formation.leader

    def start_of(self, sysid: int) -> VehicleStart:
        return next(s for s in self.starts if s.sysid == sysid)

    def with_followers(self, n_followers: int, spacing_m: float = 2.0, cross_links: bool = False,
                       shape: FormationShape = FormationShape.V) -> Scenario:
        """The same reference with ``n_followers`` followers in ``shape``
        (:func:`gcs.control.shapes.shaped_formation`: a V, a grid or a ring whose graph is at
        most about sqrt(N) edges deep), starting on the ground behind the leader on a grid
        ``spacing_m`` apart. In the V each follower keeps its offset from a follower ahead of it
        on its arm (follower-follower edges).

        ``cross_links`` (V only) adds mutual edges between the two followers of each rank.
        Measured (spiral, 60 s, P2): without them every follower forms within 30 s; with them the
        far followers keep oscillating (errors 0.1-0.25 m at 60 s): each edge adds one sample of
        delay to a loop that now closes on itself, and the attitude loop's lag does the rest.
        """
        shape = FormationShape(shape)
        if cross_links and shape is FormationShape.V:
            formation = v_formation(n_followers, spacing_m=spacing_m, cross_links=True, leader=self.leader)
        else:
            formation = shaped_formation(shape, n_followers, spacing_m=spacing_m, leader=self.leader)
        lead = self.start_of(self.leader)
        cols = math.ceil(math.sqrt(n_followers))
        starts = [lead]
        for k, sysid in enumerate(formation.followers):
            row, col = divmod(k, cols)
            starts.append(VehicleStart(sysid, (lead.p_enu_m[0] + (col - (cols - 1) / 2) * spacing_m,
                                               lead.p_enu_m[1] - (row + 1) * spacing_m, 0.0)))
        suffix = "" if shape is FormationShape.V else f"-{shape.value}"
        return Scenario(f"{self.name}-{n_followers}f{suffix}", self.reference, formation, tuple(starts),
                        self.duration_s, self.d_safe_m)  # (faults name the old agents: dropped)


def builtin_scenario(name: ScenarioName | str) -> Scenario:
    """The paper's Example One (``line``, eq. (27)) and Example Two (``spiral``, eq. (28)); ``swap``."""
    which = ScenarioName(name)
    if which is ScenarioName.SWAP:
        return Scenario(which.value, HoverReference((0.0, 0.0, 2.0)),
                        formation_from_slots(_SWAP_SLOTS, [(2, 1), (3, 1)]), scenario_starts(which), 20.0)
    ref: Reference = LineReference() if which is ScenarioName.LINE else SpiralReference()
    duration_s = 30.0 if which is ScenarioName.LINE else 40.0
    return Scenario(which.value, ref, paper_formation(), scenario_starts(which), duration_s)


def _reference_from_table(table: Any, where: str) -> Reference:
    if not isinstance(table, dict) or "kind" not in table:
        raise ValueError(f"{where}: [reference] needs kind = one of {sorted(_REFERENCE_KINDS)}")
    kind = table["kind"]
    cls = _REFERENCE_KINDS.get(kind)
    if cls is None:
        raise ValueError(f"{where}: unknown reference kind {kind!r}; expected one of {sorted(_REFERENCE_KINDS)}")
    fields = {k: v for k, v in table.items() if k != "kind"}
    allowed = {f.name for f in dataclasses.fields(cls)}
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


def load_scenario(path: str | Path, params: QuadParams = PAPER_QUAD) -> Scenario:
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
        d_safe_m = 0.9             # optional, top level: the minimum separation (default 4 arm lengths)

    Every problem is a ValueError naming the file and the entry (slots closer than d_safe too);
    so is a reference the leader's vehicle (``params``) cannot follow (:func:`check_reference_flyable`).
    """
    path = Path(path)
    doc = read_toml(path)
    starts = _starts_of(doc, path)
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
    d_safe = doc.get("d_safe_m", DEFAULT_D_SAFE_M)
    if not isinstance(name, str) or isinstance(duration, bool) or not isinstance(duration, (int, float)):
        raise ValueError(f"{where}: name must be a string and duration_s a number")
    try:
        faults = parse_faults(doc.get("fault"), formation.agents, float(duration))
        scenario = Scenario(name, reference, formation, starts, float(duration), d_safe, faults)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    check_reference_flyable(scenario, where, params)
    return scenario


def check_reference_flyable(scenario: Scenario, where: str, params: QuadParams = PAPER_QUAD) -> None:
    """Refuse a reference the leader's vehicle cannot follow from its start (too fast, too
    much acceleration for the rotor and tilt limits; :mod:`gcs.control.envelope`): a
    ValueError naming ``where`` and the [reference] entry, before anything flies."""
    problem = reference_problem(scenario.reference, scenario.start_of(scenario.leader).p_enu_m,
                                scenario.duration_s, params)
    if problem is not None:
        kind = next((k for k, cls in _REFERENCE_KINDS.items() if type(scenario.reference) is cls),
                    type(scenario.reference).__name__)
        raise ValueError(f"{where}: [reference] {kind!r} cannot be followed: it {problem}")


def resolve_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a scenario file."""
    names = [s.value for s in ScenarioName]
    if name_or_path in names:
        return builtin_scenario(name_or_path)
    if name_or_path.endswith(".toml") or Path(name_or_path).exists():
        return load_scenario(name_or_path)
    raise ValueError(f"unknown scenario {name_or_path!r}: expected one of {names} or a .toml file")
