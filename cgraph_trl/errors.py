"""The kit's user-facing errors: the recipes print them as one line and exit non-zero (no traceback)."""

from __future__ import annotations

__all__ = ["CheckpointError", "ConfigError", "MissingExtraError", "TrainingStopped"]


class ConfigError(ValueError):
    """A configuration that cannot run: a bad value, an unknown task or agent, a resume folder without a checkpoint.
    The message names the option and what it accepts."""


class CheckpointError(ValueError):
    """A file that should be a checkpoint cannot be read as one; the message names the file and why."""


class MissingExtraError(ImportError):
    """A recipe or backend needs an optional dependency that is not installed; the message names the extra that
    installs it (``pip install -e ".[ray]"``)."""


class TrainingStopped(KeyboardInterrupt):
    """Training was asked to stop by a signal (SIGINT or SIGTERM: a time limit, a scheduler, Ctrl-C) and stopped at a
    batch boundary after writing its checkpoint, so ``--resume`` goes on from there. ``signum`` is the signal; the
    recipes then die by it, so a runner sees the process as killed by that signal, as before."""

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.signum = signum
