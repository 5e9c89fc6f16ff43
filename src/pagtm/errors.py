"""Errors that name a value the user set (an option, an argument, an environment variable).

The command line ends with exit code 2 for these, as for any bad option value, and 1 for
every other error."""

from __future__ import annotations


class InputError(ValueError):
    """A value the user chose cannot work here; the message names it and the fix."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be read, or does not fit the requested DINOv2 architecture."""
