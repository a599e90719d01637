"""The formation controllers as pure math: numpy, casadi and osqp only (no I/O, no clocks)."""
