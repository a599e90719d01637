"""Zenoh between agents and viewers: sessions, key expressions, the bus."""
