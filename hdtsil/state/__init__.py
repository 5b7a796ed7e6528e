"""Plain-data state, checkpoints, atomic files, metrics logs and run directories."""
