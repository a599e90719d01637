"""The formation service, live: the agents flown over MAVLink and Zenoh (docs/architecture.md).

``config`` settings and run state, ``service`` threads and the run loop, ``step`` one step's
decisions (pure), ``actions`` commands carried out, ``failsafe`` freshness and HOLD,
``predict`` latency compensation, ``neighbours`` what agents hear, ``commands`` the viewers'
command rules, ``timing`` the step grid and lead, ``setpoints`` the setpoint stream,
``spread`` a swarm over processes, ``status`` what viewers are told, ``record`` the logs.

The three names below are imported when first used: a module that needs one small part
(``mavswarm simulate`` takes ``setpoints.SETPOINT_COPIES``) does not load the whole service
with its MAVLink and Zenoh links (about 0.3 s).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from gcs.service.commands import Phase
    from gcs.service.config import ServiceConfig
    from gcs.service.service import FormationService

__all__ = ["FormationService", "Phase", "ServiceConfig"]

_WHERE = {"FormationService": "gcs.service.service", "Phase": "gcs.service.commands",
          "ServiceConfig": "gcs.service.config"}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
