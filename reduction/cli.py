"""Command-line registration for the reduction stage (import-light: heavy imports in handlers)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """Add this stage's subcommands to the kneerig parser."""
