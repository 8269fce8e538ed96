"""Force-fight controllers of the rig (feedback PI from an LQ output regulator, GRNN feedforward).

Filled by the force-fight issues; the rig runs without them (uncompensated).
"""
