"""CLI command modules; each defines ``register(app)``. Heavy imports stay inside commands."""
