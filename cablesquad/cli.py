"""What every console command shares: a user's mistake is one clear line and exit 1, never a
traceback; output that stays whole in logs and cron mails. Uses click and rich; the estimator
runtime never imports this module."""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click
from rich.console import Console

from cablesquad.errors import Busy, UserError
from cablesquad.jsonfile import to_json
from cablesquad.paths import config_path

F = TypeVar("F", bound=Callable[..., Any])
CONTEXT_SETTINGS = {"help_option_names": ["-h", "--help"]}
PIPED_WIDTH = 1000  # columns when the output is not a terminal: rich would cut tables to 80
json_option = click.option(
    "--json", "as_json", is_flag=True, help="Print the result as JSON on stdout (progress and warnings stay on stderr)."
)


def wide_console(stderr: bool = False) -> Console:
    """A rich console for stdout (or stderr); piped to a file or a mail, wide enough that no table or line is cut."""
    out = Console(stderr=stderr)
    if not out.is_terminal:
        out.width = PIPED_WIDTH
    return out


def print_json(value: object) -> None:
    """`value` on stdout as one strict JSON document (a non-finite number is a bug: ValueError), for `--json`."""
    click.echo(to_json(value))


def reported(command: F) -> F:
    """Decorate a click command so that a `UserError` or `Busy` becomes a ClickException with its message."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except (UserError, Busy) as exc:
            raise click.ClickException(str(exc)) from None

    return wrapper  # type: ignore[return-value]


class ConfigFile(click.ParamType):
    """A config given as a path or as the name of a packaged one (`--robot paper-table3`); an
    unknown name is one line listing the packaged names, exit 1."""

    name = "path|name"

    def __init__(self, kind: str) -> None:
        self.kind = kind

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Path:
        try:
            return config_path(value, self.kind)
        except UserError as exc:
            raise click.ClickException(str(exc)) from None


def home_folder_option(flag: str, dest: str, default: Callable[[], Path], help: str) -> Callable[[F], F]:
    """An option for a folder whose default lies in the data home (`--registry`, `--store`, ...),
    shown in `--help` as `$CABLESQUAD_HOME/<name>` and resolved when the command runs."""
    return click.option(
        flag,
        dest,
        type=click.Path(file_okay=False, path_type=Path),
        default=default,
        show_default=f"$CABLESQUAD_HOME/{default().name}",
        help=help,
    )


def robot_file_option(dest: str, help: str = "Robot config (a file or a packaged name).") -> Callable[[F], F]:
    """`--robot`: a robot file or the name of a packaged one, the published robot by default."""
    return click.option("--robot", dest, type=ConfigFile("robot"), default="paper-table3", show_default=True, help=help)
