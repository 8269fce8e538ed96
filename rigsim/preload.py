"""Imported by the sweep workers' forkserver: loads the compiled rig loop once in the server, so every
worker forked from it starts with the loop in memory instead of loading it from the disk cache."""

from .sim import load_kernels

load_kernels()
