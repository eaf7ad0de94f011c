"""CLI error reporting shared by every console command: a user's mistake is one clear line and
exit 1, never a traceback. Uses click; the estimator runtime never imports this module."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import click

from cablesquad.errors import Busy, UserError

F = TypeVar("F", bound=Callable[..., Any])
CONTEXT_SETTINGS = {"help_option_names": ["-h", "--help"]}


def reported(command: F) -> F:
    """Decorate a click command so that a `UserError` or `Busy` becomes a ClickException with its message."""
    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except (UserError, Busy) as exc:
            raise click.ClickException(str(exc)) from None
    return wrapper  # type: ignore[return-value]
