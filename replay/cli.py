"""`replay` console command; its subcommands arrive with the issue that builds this package."""

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """The cascaded estimator over logs, audited in Rerun."""
