"""Torch models and their training loops (imported only by commands that need torch)."""
