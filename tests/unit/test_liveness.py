"""When a silent vehicle counts as lost (gcs.links.mavlink.liveness.is_lost)."""

from __future__ import annotations

from gcs.links.mavlink.liveness import is_lost
from gcs.links.mavlink.types import LinkConfig

CFG = LinkConfig()  # lost_after_sim_s 5, frozen_lost_after_s 10


def test_heartbeat_within_the_wall_limit_is_alive() -> None:
    assert not is_lost(1.0, 2.0, 0.0, 100.0, CFG, quiet_wall_s=1.0)


def test_a_vehicle_whose_swarm_ran_on_without_a_word_from_it_is_lost() -> None:
    assert is_lost(3.0, 2.0, 10.0, 16.0, CFG, quiet_wall_s=3.0)


def test_a_starved_host_behind_the_others_but_still_sending_is_not_lost() -> None:
    """Before lockstep binds the hosts, one starved host's clock lags another's by seconds;
    its heartbeats come late but its datagrams keep coming."""
    assert not is_lost(3.0, 2.0, 10.0, 17.0, CFG, quiet_wall_s=0.2)


def test_silence_past_the_frozen_limit_is_lost_whatever_the_clocks() -> None:
    assert is_lost(10.5, 2.0, 10.0, 10.0, CFG, quiet_wall_s=0.1)
    assert is_lost(3.0, 2.0, 0.0, None, CFG)  # no hub: wall time alone
