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
