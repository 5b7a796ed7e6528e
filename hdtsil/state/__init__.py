"""Plain-data state, checkpoints, atomic files and run directories."""
