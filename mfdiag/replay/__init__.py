"""Log replay and metrics."""
