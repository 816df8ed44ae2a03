"""Shipped study configurations (TOML), loadable by name: ``--config paper``."""
