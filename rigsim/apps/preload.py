"""Imported by the sweep workers' forkserver: ties the server's life to the sweep process's, then loads
the compiled rig loop once in the server, so every worker forked from it starts with the loop in memory
instead of loading it from the disk cache."""

from rigsim.base.processes import die_with_parent
from rigsim.simulation.shipped import load_kernels

die_with_parent()  # the forkserver: when the sweep process dies (even by SIGKILL), so does the server
load_kernels()
