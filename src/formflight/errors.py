"""Errors that are the user's to fix: printed as one line by the CLI (exit status 2)."""

from __future__ import annotations


class UserError(Exception):
    """A mistake in the user's input (a path, an option, a file's content)."""
