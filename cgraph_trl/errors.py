"""The kit's user-facing errors: the recipes print them as one line and exit non-zero (no traceback)."""

from __future__ import annotations

__all__ = ["CheckpointError", "ConfigError"]


class ConfigError(ValueError):
    """A configuration that cannot run: a bad value, an unknown task or agent, a resume folder without a checkpoint.
    The message names the option and what it accepts."""


class CheckpointError(ValueError):
    """A file that should be a checkpoint cannot be read as one; the message names the file and why."""
