"""Environment backends for the ``vlasteer.environment`` seam: the built-in tabletop, and LIBERO."""
