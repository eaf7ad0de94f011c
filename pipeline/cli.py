"""`pipeline` console command; its subcommands arrive with the issue that builds this package."""

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """Versioned datasets from field logs and inverse-kinematics simulation, and geometry calibration."""
