"""When a silent vehicle counts as lost: by wall time, and by the swarm's simulated clock.

A vehicle host starved of CPU runs its vehicles' clock slower; with lockstep the whole
swarm then waits for it (every vehicle waits for its setpoint, the service waits for every
vehicle's sample), so a silence measured in wall seconds says nothing about whether it is
gone. So a vehicle is lost only when its HEARTBEAT has been silent for ``lost_after_wall_s``
AND either the swarm's clock (the latest sample stamp any vehicle of the hub sent) has run
``LinkConfig.lost_after_sim_s`` past the vehicle's own last stamp while nothing at all came
from it for ``lost_after_wall_s`` (the others live on without it), or the silence has lasted
``LinkConfig.frozen_lost_after_s`` of wall time (the whole swarm stands still: after that
long a dead vehicle is called lost anyway, so a swarm waiting for a vanished host does not
wait for ever). Hosts lag on their own before lockstep binds them (no setpoint stream yet):
one starved host's clock may then be seconds behind another's, but its datagrams keep
coming, so its vehicles are not lost. Without a swarm clock (a link of its own, no hub) wall
time alone decides, as before.
"""

from __future__ import annotations

from gcs.links.mavlink.types import LinkConfig

__all__ = ["is_lost"]


def is_lost(silent_wall_s: float, lost_after_wall_s: float, own_sim_s: float, swarm_sim_s: float | None,
            config: LinkConfig, quiet_wall_s: float = 0.0) -> bool:
    """A connected vehicle whose HEARTBEAT has been silent for ``silent_wall_s``: is it lost?
    ``own_sim_s``: its own clock as last heard; ``swarm_sim_s``: the swarm's (None: no hub);
    ``quiet_wall_s``: how long nothing at all came from it."""
    if silent_wall_s <= lost_after_wall_s:
        return False
    if swarm_sim_s is None:
        return True
    return (swarm_sim_s - own_sim_s > config.lost_after_sim_s and quiet_wall_s > lost_after_wall_s) \
        or silent_wall_s > config.frozen_lost_after_s
