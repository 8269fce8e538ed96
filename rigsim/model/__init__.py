"""The rig as a model: parameters, the MJCF, imperfections, the static and linear models."""
