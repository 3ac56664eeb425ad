"""The one exception hierarchy of gridtick.

Every error subclasses the builtin a caller would catch anyway, so
``except ValueError`` keeps working for code that does not know gridtick.
"""

from __future__ import annotations

__all__ = [
    "ConfigurationError",
    "GridtickError",
    "ImageError",
    "ImageFieldError",
    "ReplicaError",
    "SchedulerStateError",
    "SignatureError",
    "TaskFailedError",
    "TimerError",
    "WorkerFailedError",
]


class GridtickError(Exception):
    """Base class of every error gridtick raises on purpose."""


class ConfigurationError(GridtickError, ValueError):
    """A registration or option was rejected; nothing was changed.

    The message names the argument, shows the value and states the rule.
    """


class SignatureError(ConfigurationError, TypeError):
    """A callable or trigger of the wrong kind was given."""


class ImageFieldError(ConfigurationError, TypeError):
    """A process image write named an unknown field or a value its type rejects.

    Nothing was written: the side's snapshot is as it was.
    """


class ImageError(GridtickError, RuntimeError):
    """A process image cannot do this now.

    It is closed, its segment is gone or holds another layout, or another writer
    holds the side.
    """


class ReplicaError(GridtickError, RuntimeError):
    """A replica set's coordinator cannot be reached or refused (``Scheduler(replicas=...)``).

    At start, nothing is left running and no lock is left held; the message names the
    coordinator's endpoint. While running, the scheduler retries in the background.
    """


class SchedulerStateError(GridtickError, RuntimeError):
    """The operation is not allowed in the scheduler's current state."""


class TaskFailedError(GridtickError, RuntimeError):
    """A task whose ``on_fault`` policy is ``"stop"`` failed; ``__cause__`` is its error."""


class TimerError(GridtickError, OSError):
    """The master timer could not be created, armed or read."""


class WorkerFailedError(GridtickError, RuntimeError):
    """A ``gridtick.Worker``'s process failed: its build or run raised, or it died.

    ``traceback`` is the child's traceback text (``None`` if it died without
    one, e.g. killed by a signal), also attached as a note so that it shows
    under the parent's own traceback; ``exitcode`` is the process's exit
    status (negative: the signal that ended it).
    """

    def __init__(
        self, message: str, *, traceback: str | None = None, exitcode: int | None = None
    ) -> None:
        super().__init__(message)
        self.traceback = traceback
        self.exitcode = exitcode
        if traceback:
            self.add_note(f"Traceback in the worker process:\n{traceback.rstrip()}")


for _name in __all__:  # public names: ``gridtick.X`` in reprs and tracebacks (as __init__ does)
    globals()[_name].__module__ = "gridtick"
del _name
