"""`training` console command; its subcommands arrive with the issue that builds this package."""

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """Lightning training of the pose network, model artifacts, registry and scheduled retraining."""
