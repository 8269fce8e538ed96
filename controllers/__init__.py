"""rigsim's force-fight controllers (installed as ``rigsim.controllers``): the controller interface,
the PI feedback from an LQ output regulator, the GRNN feedforward, their design and analysis."""
