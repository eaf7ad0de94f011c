"""Output piped to a log or a mail stays whole: rich cuts tables to 80 columns when stdout is no terminal."""

from __future__ import annotations

import subprocess
import sys

TABLE = (
    "from rich.table import Table\n"
    "from cablesquad.cli import wide_console\n"
    "table = Table('dataset', 'sources')\n"
    "table.add_row('d' * 70, 's' * 90)\n"
    "wide_console().print(table)\n"
)


def test_a_piped_table_is_printed_whole():
    result = subprocess.run([sys.executable, "-c", TABLE], capture_output=True, text=True, timeout=60, env={"TERM": "dumb"})
    assert result.returncode == 0, result.stderr
    assert "d" * 70 in result.stdout and "s" * 90 in result.stdout
    assert "…" not in result.stdout


def test_rich_alone_would_cut_it():
    """The failure this guards against, shown on rich's own console."""
    plain = TABLE.replace("from cablesquad.cli import wide_console\n", "from rich.console import Console\n").replace(
        "wide_console()", "Console()"
    )
    result = subprocess.run([sys.executable, "-c", plain], capture_output=True, text=True, timeout=60, env={"TERM": "dumb"})
    assert "s" * 90 not in result.stdout
