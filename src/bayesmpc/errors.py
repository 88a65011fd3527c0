"""The errors bayesmpc raises for things a user can fix, and their exit codes.

Every user-facing failure is a :class:`BayesMPCError`. Each subclass carries the
``exit_code`` the ``bayesmpc`` command returns for it (``docs/reliability.md`` lists
them). Subclasses also derive from the built-in exception a caller would expect
(``ValueError`` for bad values, ``FileNotFoundError`` for a missing input, ...), so
``except ValueError`` keeps working.

=====  ==========================================================================
code   meaning
=====  ==========================================================================
0      success
1      internal error (a bug: please report it with the ``--debug`` traceback)
2      bad input: a command-line flag, a configuration file, a data set, a
       missing input file (argparse's usage errors are 2 as well)
3      a damaged or mismatched artifact (model file, stage output, record)
4      a run-directory conflict: another command holds the lock, or the command
       would overwrite results it did not produce (``--force`` to allow)
5      the file system refused: permission denied, read-only, disk full
6      the computation failed (e.g. every MPC solve of a closed loop failed,
       some campaign runs failed)
7      the Dask scheduler could not be reached
130    interrupted (Ctrl-C / SIGINT, or SIGTERM); finished stages and runs are kept
=====  ==========================================================================
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_INPUT = 2
EXIT_ARTIFACT = 3
EXIT_CONFLICT = 4
EXIT_FILESYSTEM = 5
EXIT_COMPUTATION = 6
EXIT_SCHEDULER = 7
EXIT_INTERRUPTED = 130

EXIT_CODES: dict[int, str] = {
    EXIT_OK: "success",
    EXIT_INTERNAL: "internal error (a bug; rerun with --debug for the traceback)",
    EXIT_INPUT: "bad input: flag, configuration file, data set or missing input file",
    EXIT_ARTIFACT: "damaged or mismatched artifact (model file, stage output or record)",
    EXIT_CONFLICT: "run-directory conflict: locked, or would overwrite foreign results",
    EXIT_FILESYSTEM: "file system error: permission denied, read-only, disk full",
    EXIT_COMPUTATION: "the computation failed (all solves failed, campaign runs failed)",
    EXIT_SCHEDULER: "the Dask scheduler could not be reached",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C or SIGTERM); finished work is kept",
}
"""Every exit code of the ``bayesmpc`` command and what it means."""


class BayesMPCError(Exception):
    """Base of every error a user can fix; ``exit_code`` is the command's exit status."""

    exit_code = EXIT_INTERNAL


class InputError(BayesMPCError, ValueError):
    """A bad value: command-line flag, function argument or setting."""

    exit_code = EXIT_INPUT


class ConfigError(InputError):
    """A configuration (TOML) file is malformed or holds a bad value; names file, section, key."""


class DataError(InputError):
    """``dataset.csv`` (or another input table) is malformed; names file, column and row."""


class MissingInputError(BayesMPCError, FileNotFoundError):
    """A required input file or directory does not exist."""

    exit_code = EXIT_INPUT


class ArtifactError(BayesMPCError, ValueError):
    """An artifact file is missing, damaged, of the wrong kind or version, or inconsistent."""

    exit_code = EXIT_ARTIFACT


class StaleOutputError(ArtifactError):
    """A stage output no longer matches its record and cannot be recomputed safely."""


class RunDirectoryError(BayesMPCError, RuntimeError):
    """A run-directory conflict: it is locked, or holds results this command did not make."""

    exit_code = EXIT_CONFLICT


class RunDirectoryLockedError(RunDirectoryError):
    """Another bayesmpc command is writing into the same run directory."""


class ForeignDataError(RunDirectoryError):
    """The command would overwrite results it did not produce (``--force`` allows it)."""


class OutputNotWritableError(BayesMPCError, PermissionError):
    """An output directory cannot be written (checked before any work starts)."""

    exit_code = EXIT_FILESYSTEM


class ComputationError(BayesMPCError, RuntimeError):
    """The computation itself failed, e.g. every MPC solve of a closed loop failed."""

    exit_code = EXIT_COMPUTATION


class SchedulerUnreachableError(BayesMPCError, ConnectionError):
    """The Dask scheduler given by ``--scheduler`` could not be reached."""

    exit_code = EXIT_SCHEDULER
