"""One error hierarchy: a `UserError` is a mistake in what the user gave (a file, a config, a
name, data); every console command reports it as one line and exits 1. Anything else is a bug
and keeps its traceback."""

from __future__ import annotations


class CablesquadError(Exception):
    """Base of every error the project raises on purpose."""


class UserError(CablesquadError, ValueError):
    """Bad input or an unusable file, folder or setting, with a message that names what and why."""


class Busy(CablesquadError):
    """A resource (a registry, a store) is held by another process; try again later."""
