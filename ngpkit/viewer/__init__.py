"""Live viewer: `ngp view RUN` or `ngp train ... --view` (see server.py)."""
