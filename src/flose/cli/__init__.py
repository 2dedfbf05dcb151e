"""The ``flose`` command line: thin wrappers that check their flags and files, call the library, print and write.

Exit codes: see :mod:`flose.cli.app`. One module per group of commands; importing them registers the commands.
"""

from flose.cli import data, predict, train  # noqa: F401 (registers the commands)
from flose.cli.app import app, main

__all__ = ["app", "main"]
