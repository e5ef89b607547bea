"""Packaged robot descriptions (TOML)."""
