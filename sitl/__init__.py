"""The simulated world: launching many vehicles, scenarios, the offline runner, faults."""
