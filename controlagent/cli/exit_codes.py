"""The one place that maps failures of CLI commands to a message and an exit status.

Every command is wrapped in :func:`cli_command`: whatever goes wrong ends in one line
``error: ...`` on stderr and a documented status, never a traceback (``--debug`` or
``CONTROLAGENT_DEBUG=1`` adds one):

====  ==============================================================================
0     success
1     the design or check ran and failed its requirements (``evaluate``, ``design``;
      ``models verify`` on a hash mismatch)
2     bad input, a broken environment (unwritable output, corrupt run directory, a
      model file that fails its check, a server that stops answering) or an internal
      error
130   interrupted (Ctrl-C; SIGTERM to ``finetune train``, which saves a checkpoint first)
143   ended by SIGTERM (128 + 15; no handler: outputs are whole lines or renamed into place)
====  ==============================================================================
"""

from __future__ import annotations

import functools
import os
import traceback
from collections.abc import Callable
from typing import Any, NoReturn, TypeVar

import typer

from controlagent.errors import ControlAgentError

EXIT_OK, EXIT_FAILED, EXIT_ERROR, EXIT_INTERRUPTED = 0, 1, 2, 130

F = TypeVar("F", bound=Callable[..., Any])

_debug = False


def set_debug(on: bool) -> None:
    """Show tracebacks of errors (the ``--debug`` flag)."""
    global _debug
    _debug = on


def debugging() -> bool:
    """Whether tracebacks are shown (``--debug`` or ``CONTROLAGENT_DEBUG=1``)."""
    return _debug or os.environ.get("CONTROLAGENT_DEBUG", "") not in ("", "0")


class UsageError(ControlAgentError):
    """A command line the command refuses: a flag's value, or flags missing or at odds."""


def fail(message: str) -> NoReturn:
    """Refuse the command line; :func:`cli_command` prints ``error: message`` and exits 2."""
    raise UsageError(message)


def input_error(exc: ValueError) -> NoReturn:
    """Raise ``exc`` as an input error: a plain :class:`ValueError` of a command's inputs is the user's too."""
    if isinstance(exc, ControlAgentError):
        raise exc
    raise UsageError(str(exc)) from exc


def describe(exc: BaseException) -> str:
    """A one-line message for an exception a command did not handle itself."""
    if isinstance(exc, ControlAgentError):
        text = str(exc)
    elif isinstance(exc, OSError):
        what = exc.strerror or str(exc) or type(exc).__name__
        text = f"{exc.filename}: {what}" if exc.filename else what
    elif isinstance(exc, RecursionError):
        text = "the input is nested too deeply"
    elif isinstance(exc, MemoryError):
        text = "out of memory"
    else:
        text = f"internal error ({type(exc).__name__}: {exc}); rerun with --debug for a traceback"
    return " ".join(text.split()) or type(exc).__name__


def cli_command(fn: F) -> F:
    """Run a command with every failure mapped to one stderr line and an exit status."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, typer.TyperException):
            raise
        except KeyboardInterrupt:
            if debugging():
                traceback.print_exc()
            _say("interrupted")
            raise typer.Exit(EXIT_INTERRUPTED) from None
        except Exception as exc:  # noqa: BLE001 - the point: nothing reaches the user as a traceback
            if debugging():
                traceback.print_exc()
            _say(f"error: {describe(exc)}")
            raise typer.Exit(EXIT_ERROR) from None

    return wrapper  # type: ignore[return-value]


def _say(line: str) -> None:
    try:
        typer.echo(line, err=True)
    except (OSError, ValueError):  # stderr closed or broken: the exit status still tells
        pass
