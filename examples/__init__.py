"""Example user controllers for rigsim's force-fight controller interface (``rigsim.simulation.controller``)."""
