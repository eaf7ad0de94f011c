"""One way for every console command to report a user's mistake: a clear line, exit 1, no traceback."""

from __future__ import annotations

import functools
from collections.abc import Callable

import click


def reported(*errors: type[Exception]) -> Callable:
    """Decorate a click command so that `errors` become a ClickException with their message."""
    def decorate(command):
        @functools.wraps(command)
        def wrapper(*args, **kwargs):
            try:
                return command(*args, **kwargs)
            except errors as exc:
                raise click.ClickException(str(exc)) from None
        return wrapper
    return decorate
