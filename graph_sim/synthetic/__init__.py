"""The embedded synthetic benchmark: procedurally generated multi-room houses."""
