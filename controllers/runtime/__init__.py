"""Controllers that run in the rig loop."""
