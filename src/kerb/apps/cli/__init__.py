"""The ``kerb`` command line: :func:`main` and one module per command group."""

from kerb.apps.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
