"""The ``softrom`` command line."""

import click
from softrom.pipeline import __version__


@click.group()
@click.version_option(__version__, prog_name="softrom")
def main() -> None:
    """softrom: reduced-order FEM models and real-time MPC for soft robots."""


def _register_commands() -> None:
    from softrom.pipeline.commands import build, control, fem

    for module in (fem, build, control):
        module.register(main)


_register_commands()

if __name__ == "__main__":
    main()
