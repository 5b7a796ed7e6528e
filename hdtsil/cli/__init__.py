"""Command lines: train, sweep, export (the only place that resolves names from text)."""
