"""The ``lifelong`` console script (``pipeline.cli:main``) and its commands, one module per command."""

from pipeline.cli.app import main

__all__ = ["main"]
