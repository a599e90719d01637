"""Edges of the service: ``mavlink`` (to each vehicle), ``zenoh`` (between agents and
viewers) and ``wire`` (the binary payloads the bus carries)."""
