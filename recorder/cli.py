"""`recorder` console command; its subcommands arrive with the issue that builds this package."""

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """Encoder streams from the robot into crash-safe MCAP logs, and the log reader other packages use."""
