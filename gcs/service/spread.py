"""How the processes of a spread swarm (``mavswarm formation --agent S``) start together, as
offline from t = 0 at rest: the leader's process waits for its followers' liveliness tokens;
a process without the leader repeats its agents' at-rest states and takes the first leader
step stamped ahead of its clock as its t_0 (docs/architecture.md, "Threads and time").
Wall-clock waits on the caller's stop event; sim times come from the caller's functions.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Collection, Iterable, Mapping

from gcs.agents import initial_neighbour_data
from gcs.control.follower_mpc import InfoPattern, NeighbourData
from gcs.links.mavlink.telemetry import VehicleTelemetry
from gcs.links.wire import Role
from gcs.service.predict import view_of
from vehicles.dynamics import DynamicsModel

__all__ = ["FOLLOWERS_READY_WALL_S", "AT_REST_EVERY_WALL_S", "wait_for_followers", "wait_leader_step",
           "at_rest_states"]

log = logging.getLogger(__name__)

FOLLOWERS_READY_WALL_S = 1.0  # after their tokens: time for spread followers to reach their vehicles
AT_REST_EVERY_WALL_S = 0.1  # a waiting follower process repeats its at-rest state this often


def wait_for_followers(remote: Collection[int], alive: Callable[[], frozenset], wait_s: float,
                       stop: threading.Event) -> None:
    """The leader's process: until every follower in ``remote`` has its liveliness token (then
    ``FOLLOWERS_READY_WALL_S`` more), or ``wait_s`` wall seconds have passed."""
    if not remote or wait_s <= 0:
        return
    log.info("waiting for followers %s to be alive on the bus (up to %.0f s)", sorted(remote), wait_s)
    deadline = time.monotonic() + wait_s
    while not stop.is_set():
        missing = {s for s in remote if (Role.FOLLOWER, s) not in alive()}
        if not missing:
            stop.wait(FOLLOWERS_READY_WALL_S)
            return
        if time.monotonic() > deadline:
            log.warning("followers %s not alive after %.0f s: starting without them (they join later)",
                        sorted(missing), wait_s)
            return
        stop.wait(0.05)


def wait_leader_step(leader_id: int, leader_stamps: Callable[[], Iterable[float]], sim_now: Callable[[], float],
                     say_at_rest: Callable[[], None], timeout_s: float, stop: threading.Event) -> float | None:
    """A leaderless process: the t_k of the first leader message stamped ahead of ``sim_now()``
    (its vehicle's clock), calling ``say_at_rest`` every ``AT_REST_EVERY_WALL_S`` meanwhile;
    None if none comes within ``timeout_s`` wall (logged) or on stop."""
    log.info("waiting for the leader's next step on the bus (up to %.0f s)", timeout_s)
    deadline = time.monotonic() + timeout_s
    said = -math.inf
    while not stop.is_set():
        if time.monotonic() - said > AT_REST_EVERY_WALL_S:
            said = time.monotonic()
            say_at_rest()
        t_now = sim_now()
        ahead = [t for t in leader_stamps() if t > t_now + 1e-3]
        if ahead:
            log.info("the leader's step at t = %.3f s (%.3f s ahead): starting there", min(ahead), min(ahead) - t_now)
            return min(ahead)
        if time.monotonic() > deadline:
            log.error("no step of the leader (agent %d) heard within %.0f s: not starting", leader_id, timeout_s)
            return None
        stop.wait(0.002)
    return None


def at_rest_states(snaps: Mapping[int, VehicleTelemetry], model: DynamicsModel, sample_s: float, horizon: int,
                   info: InfoPattern) -> dict[int, NeighbourData]:
    """Each vehicle's state at rest with no plan (offline's data before the first step),
    stamped with its sample time: what a spread process publishes before it starts."""
    return {s: initial_neighbour_data(s, view_of(sn, model), sn.t_sim_s + sample_s, sample_s, horizon, info)
            for s, sn in snaps.items()}
