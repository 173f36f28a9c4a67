"""CLI commands: control (placeholder, filled in by its owner)."""

import click


def register(main: click.Group) -> None:
    """Add this module's commands to the softrom group."""
