"""The formation service: controllers (pure math), links (MAVLink, Zenoh), the service."""
