"""Scenarios, the simulator, the controller protocol and metrics."""
