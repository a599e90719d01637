"""The formation service, live: the agents flown over MAVLink and Zenoh (docs/architecture.md).

``config`` settings and run state, ``service`` threads and the run loop, ``step`` one step's
decisions (pure), ``actions`` commands carried out, ``failsafe`` freshness and HOLD,
``predict`` latency compensation, ``neighbours`` what agents hear, ``commands`` the viewers'
command rules, ``timing`` the step grid and lead, ``setpoints`` the setpoint stream,
``spread`` a swarm over processes, ``status`` what viewers are told, ``record`` the logs.
"""

from gcs.service.commands import Phase
from gcs.service.config import ServiceConfig
from gcs.service.service import FormationService

__all__ = ["FormationService", "Phase", "ServiceConfig"]
