"""What a run writes: run folders, MCAP logs, the Rerun viewer, exports, figures."""
