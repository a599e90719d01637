"""The formation service's settings: one frozen record, checked when built."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from gcs.control.follower_mpc import FollowerMpcConfig, InfoPattern
from gcs.control.formation import Formation
from gcs.control.leader_nmpc import LeaderMpcConfig
from gcs.control.references import Reference
from gcs.faults import NO_FAULTS, FaultPlan
from gcs.links.zenoh.config import BusConfig
from gcs.service.commands import Phase
from vehicles.checks import check_numbers
from vehicles.dynamics import DynamicsModel
from vehicles.mavlink_signing import SigningKey
from vehicles.params import PAPER_QUAD, QuadParams

STREAM_CHOICES = ("auto", "full", "lean")  # ServiceConfig.streams (gcs.service.streams)

__all__ = ["ServiceConfig", "RunState", "InfoSwitch", "STREAM_CHOICES"]


@dataclass(frozen=True)
class ServiceConfig:
    """One formation flight, live. ``ports``: sysid -> UDP port of each vehicle flown here;
    ``hosts``: sysid -> its IPv4 address where it is not on 127.0.0.1."""

    reference: Reference
    formation: Formation
    ports: Mapping[int, int]
    bus: BusConfig
    info: InfoPattern = InfoPattern.FULL
    duration_s: float = 30.0
    scenario_name: str = "custom"
    agents: tuple[int, ...] | None = None  # None: every agent of the formation
    model: DynamicsModel = DynamicsModel.PAPER
    params: QuadParams = PAPER_QUAD
    leader: LeaderMpcConfig = field(default_factory=LeaderMpcConfig)
    follower: FollowerMpcConfig = field(default_factory=FollowerMpcConfig)
    log_dir: Path | None = None
    autostart: bool = True  # arm, offboard and start at once (else wait for START)
    exit_when_done: bool = True  # return after the scenario (else keep serving commands)
    land_at_end: bool = False
    land_on_exit: bool = True  # Ctrl-C / SIGTERM: land (else hold)
    stale_after_samples: float = 3.0
    hold_after_samples: float = 6.0
    compensate_latency: bool = True
    lockstep: bool = True  # COM_OF_TIMED = 2: a vehicle waits (bounded) for a late setpoint
    speedup_hint: float = 1.0
    connect_timeout_s: float = 30.0
    fresh_timeout_s: float = 120.0  # wall: a leaderless process waits this long for the leader's data
    followers_wait_s: float = 10.0  # wall: the leader's process of a spread swarm waits this long for them
    # SET_SCENARIO's lookup, injected (gcs may not import sitl): see gcs.service.commands.ScenarioResolver
    scenario_resolver: Callable[[str], Any] | None = None
    # metrics.json's "cpu": other processes of the run by kind (e.g. "vehicle_host": their pids)
    cpu_watch: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    hosts: Mapping[int, str] = field(default_factory=dict)
    # The scenario's [[fault]] tables and the --neighbour-* flags: the service carries out its
    # agents' and its own process faults, and impairs the neighbour links it receives (docs/faults.md).
    faults: FaultPlan = NO_FAULTS
    kill_in_process: bool = False  # a service kill fault is a dead stop in-process (demo), not a SIGKILL
    signing: SigningKey | None = None  # MAVLink 2 signing on every vehicle link (None: open)
    streams: str = "auto"  # telemetry asked of the vehicles: gcs.service.streams ("auto": lean for big swarms)

    def __post_init__(self) -> None:
        agents = tuple(self.formation.agents) if self.agents is None else tuple(int(a) for a in self.agents)
        unknown = [a for a in agents if a not in self.formation.agents]
        if unknown or not agents:
            raise ValueError(f"agents {unknown or agents} are not in the formation {self.formation.agents}")
        missing = [a for a in agents if a not in self.ports]
        if missing:
            raise ValueError(f"no vehicle port for agent(s) {missing}")
        object.__setattr__(self, "agents", agents)
        check_numbers(self, "duration_s", "stale_after_samples", "fresh_timeout_s", "speedup_hint",
                      "connect_timeout_s", above=0.0)
        check_numbers(self, "followers_wait_s", at_least=0.0)
        if not isinstance(self.faults, FaultPlan):
            raise ValueError("faults must be a FaultPlan")
        if not self.stale_after_samples < self.hold_after_samples:
            raise ValueError("need 0 < stale_after_samples < hold_after_samples")
        if self.streams not in STREAM_CHOICES:
            raise ValueError(f"streams must be one of {STREAM_CHOICES}, got {self.streams!r}")
        object.__setattr__(self, "follower", replace(self.follower, info=self.info))

    def host_of(self, sysid: int) -> str:
        return self.hosts.get(sysid, "127.0.0.1")

    @property
    def link_bind(self) -> str:
        """Where the vehicle links' sockets bind: loopback unless a vehicle is elsewhere."""
        return "127.0.0.1" if all(self.host_of(s).startswith("127.") for s in self.hosted) else "0.0.0.0"

    @property
    def hosted(self) -> tuple[int, ...]:
        """The agents this process flies (``agents``, filled in when built)."""
        assert self.agents is not None
        return self.agents


@dataclass(frozen=True)
class InfoSwitch:
    """A SET_INFO_PATTERN accepted while RUNNING: ``info`` from step ``from_step`` on."""

    info: InfoPattern
    from_step: int


@dataclass
class RunState:
    """What changes while the service runs (the control thread writes it; commands read it
    under the service's lock)."""

    info: InfoPattern
    formation: Formation
    phase: Phase = Phase.IDLE
    k_ref: int = 0  # scenario steps flown (the reference clock; paused while held)
    t_next: float | None = None  # step k_ref's sim time (None: no step due)
    first_step: bool = False  # the step after a START/RESUME (its neighbours may still be silent)
    from_rest: bool = False  # that step starts from rest on the ground: solved before t_0 is set
    t0_given: float | None = None  # a follower process's t_0: the leader's
    info_next: InfoSwitch | None = None
    steps: int = 0  # control steps flown in all
    runs: int = 1  # the run flown now (or next): START after a run, or SET_SCENARIO, begins another
    run_from_step: int = 0  # ``steps`` when this run began
    exit_code: int = 0
