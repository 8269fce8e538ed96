"""The compiled rig loop: tick kernels, signals, code generation, caches."""
