"""VLA backends for the ``vlasteer.vla`` seam: the built-in learned VLA, and any openpi policy server."""
