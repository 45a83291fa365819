"""Running the command line from tests."""

from edge_buffet.cli import main


def run(command: str, *extra: str) -> int:
    """main() on a command line written as one string (plus arguments that hold spaces)."""
    return main([*command.split(), *extra])
