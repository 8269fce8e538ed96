"""Example user controllers and a monitor for rigsim's controller interface (``rigsim.simulation.controller``),
installed as ``rigsim.examples``: ``rigsim examples`` lists them, ``rigsim examples copy NAME DEST`` copies one
into a folder of one's own to run (``--controller-path DEST``) and change."""
