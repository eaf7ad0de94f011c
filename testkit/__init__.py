"""Helpers shared by tests/ and bench/, so that neither imports the other: a `recorder record`
process started on free ports, a quick model trainer, memory measurement of a process.

Not part of the installed packages; importable from the checkout's root, where pytest and
`python -m bench` run."""
