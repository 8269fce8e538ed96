"""Applications over the library: the CLI, sweeps, the FMU, comparison with measured data."""
