"""Edges of the service: MAVLink to each vehicle, Zenoh between agents and viewers."""
