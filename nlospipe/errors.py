"""Errors a user can act on. The CLI prints their message (no traceback) and exits non-zero."""


class NlosError(Exception):
    """Base class: a problem with the user's input, files or settings."""


class SettingsError(NlosError, ValueError):
    """A rig file or settings value is invalid; the message names the key."""


class StoreError(NlosError):
    """A store is missing, of the wrong kind, too new, incomplete or damaged."""


class OutputExistsError(StoreError):
    """The output store exists and ``--overwrite`` was not given."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process is (``nlospipe.cli.main`` installs the handler) so that a
    command stops as cleanly as on Ctrl-C: a KeyboardInterrupt to every ``except``/``finally``."""


PARENT_PID_VARIABLE = "NLOSPIPE_PARENT_PID"
"""Environment variable: the process id whose death should stop this command as SIGTERM does
(batch sets it for each stage it runs; Linux only, ``nlospipe.cli.main``)."""


def default_sigterm() -> None:
    """Restore SIGTERM's default action (a pool initializer: forked helpers of a command that turns
    SIGTERM into :class:`Terminated` must still die at once when their pool terminates them)."""
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_DFL)
