"""A simulated quadrotor: parameters, physics, onboard autopilot and its MAVLink endpoint."""
