"""MJCF models shipped with r3jax (read with importlib.resources)."""
