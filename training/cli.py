"""`training`: fit the pose network on a dataset version, and manage the model registry."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import click
from rich.console import Console
from rich.table import Column, Table

from cablesquad import paths
from cablesquad.atomic import require_writable, writing_to
from cablesquad.cli import (
    CONTEXT_SETTINGS,
    ConfigFile,
    home_folder_option,
    json_option,
    print_json,
    reported,
    robot_file_option,
    wide_console,
)
from cablesquad.splits import SPLITS
from kinematics.accuracy import REPORT_COLUMNS, evaluate_estimator, report_rows
from kinematics.artifact import ArtifactError, card_field
from kinematics.cascade import CascadeEstimator
from kinematics.names import INPUTS, POSE
from kinematics.network import PoseNetwork
from kinematics.robot import Robot
from pipeline.arrays import split_for_robot, text_arrays
from pipeline.store import Store
from training.config import TrainConfig, load_train_config
from training.registry import WritableRegistry

console = wide_console(stderr=True)
PROMOTE_WAIT_S = 10.0  # a promotion waits this long for a fit or another promotion to finish; a retraining takes longer
ARTIFACT_OVERHEAD_BYTES = 256 * 1024  # card, file headers, the staging folder

registry_option = home_folder_option("--registry", "registry_dir", paths.models_dir, "Model registry folder.")
store_option = home_folder_option("--store", "store_dir", paths.datasets_dir, "Dataset store folder.")
robot_option = robot_file_option(
    "robot_path", "Robot config the model serves (must be the dataset's; a file or a packaged name)."
)
logs_option = home_folder_option("--logs", "log_dir", paths.training_logs_dir, "Where the training logger writes.")


@click.group(context_settings=CONTEXT_SETTINGS)
def main() -> None:
    """Lightning training of the pose network, model artifacts, registry and scheduled retraining."""


@main.command()
@click.option("--dataset", required=True, help="Dataset version id (or unique prefix) from `pipeline list`.")
@click.option(
    "--config",
    "config_path",
    type=ConfigFile("train"),
    default="default",
    show_default=True,
    help="Training config: a file or a packaged name (configs/train/*.yaml).",
)
@click.option("--max-epochs", type=int, help="Override the config's epoch count.")
@click.option("--max-minutes", type=float, help="Override the config's wall-clock cap (0: none).")
@click.option("--devices", type=int, help="Override the number of devices (processes on CPU).")
@click.option("--num-nodes", type=int, help="Override the number of nodes (torchrun / SLURM).")
@click.option("--strategy", type=click.Choice(["auto", "ddp", "ddp_spawn"]), help="Override the strategy.")
@click.option("--logger", type=click.Choice(["csv", "tensorboard", "mlflow", "none"]), help="Override the logger.")
@logs_option
@click.option("--fine-tune", "fine_tune", help="Start from this registered version's weights instead of from scratch.")
@click.option("--promote", is_flag=True, help="Make the new version the champion.")
@click.option("--no-progress", is_flag=True, help="No progress bar (for logs and schedulers).")
@robot_option
@store_option
@registry_option
@json_option
@reported
def fit(
    dataset,
    config_path,
    max_epochs,
    max_minutes,
    devices,
    num_nodes,
    strategy,
    logger,
    log_dir,
    fine_tune,
    promote,
    no_progress,
    robot_path,
    store_dir,
    registry_dir,
    as_json,
) -> None:
    """Train the pose network on DATASET, export the artifact, register it and print its version."""
    config = load_train_config(config_path).with_trainer(
        max_epochs=max_epochs, max_minutes=max_minutes, devices=devices, num_nodes=num_nodes, strategy=strategy, logger=logger
    )
    registry = WritableRegistry(registry_dir)
    start = registry.resolve(fine_tune) if fine_tune else None
    _require_writable(config, registry.root, log_dir)
    from training.fit import fit as run_fit  # torch and Lightning load for the commands that train only, once the config is read

    with writing_to(log_dir):
        result = run_fit(
            config,
            Robot.from_yaml(robot_path),
            store_dir,
            dataset,
            registry,
            log_dir=log_dir,
            progress=not no_progress,
            init_from=start,
        )
    if result is None:
        return
    if promote:
        with registry.locked():
            registry.set_alias("champion", result.version)
    _print_metrics(result.metrics, f"model {result.version} ({result.epochs} epochs, {result.seconds:.0f} s)")
    state = "registered" if result.new else "already registered (identical weights)"
    console.print(f"{state}: {result.folder}" + (" [bold](champion)[/bold]" if promote else ""))
    if as_json:
        print_json(
            {
                "version": result.version,
                "path": str(result.folder),
                "new": result.new,
                "champion": promote,
                "epochs": result.epochs,
                "seconds": result.seconds,
                "metrics": result.metrics,
            }
        )
    else:
        click.echo(result.version)


def _require_writable(config: TrainConfig, registry: Path, log_dir: Path) -> None:
    """Refuse before training a registry (or a log folder) that cannot take the artifact: read-only, or too full."""
    widths = [len(INPUTS), *config.model.hidden, len(POSE)]
    parameters = sum((a + 1) * b for a, b in itertools.pairwise(widths)) + 2 * (len(INPUTS) + len(POSE))
    require_writable(registry, 2 * 4 * parameters + ARTIFACT_OVERHEAD_BYTES)  # float32 in safetensors and in .pth, a card
    if config.trainer.logger != "none":
        require_writable(log_dir)


@main.command("list")
@registry_option
@json_option
@reported
def list_models(registry_dir, as_json) -> None:
    """The registered model versions, oldest first, with their validation accuracy."""
    registry = WritableRegistry(registry_dir)
    cards = registry.versions()
    named = registry.aliases()
    _warn_dangling(registry.root, named, {card["version"] for card in cards})
    aliases = {v: k for k, v in named.items()}
    listed = [
        {"version": card["version"], "alias": aliases.get(card["version"])} | _listing(card, registry.root / card["version"])
        for card in cards
    ]
    if as_json:
        print_json(listed)
        return
    if not cards:
        console.print(f"no models in {registry_dir}")
        return
    table = Table(Column("version", no_wrap=True, min_width=12), "alias", "created", "dataset", "config", "val R^2", "cascade")
    for entry in listed:
        table.add_row(entry["version"], entry["alias"] or "", *_listing_row(entry))
    wide_console().print(table)


def _warn_dangling(root: Path, aliases: dict[str, str], versions: set[str]) -> None:
    """Say so when aliases name versions the registry does not hold (an edited or foreign aliases.json)."""
    dangling = sorted(name for name, version in aliases.items() if version not in versions)
    if dangling:
        example = dangling[0]
        console.print(
            f"warning: {root / 'aliases.json'}: {len(dangling):,} of {len(aliases):,} aliases name versions not in the "
            f"registry (e.g. {example} -> {aliases[example]})",
            markup=False,
            highlight=False,
        )


def _listing(card: dict, folder: Path) -> dict:
    """created, dataset id, config name, validation R^2 and cascade convergence of a card, or `malformed`: what is wrong."""
    try:
        created, dataset = card_field(card, "created", str, folder), card_field(card, "dataset.id", str, folder)
        config, validation = card_field(card, "config.name", str, folder), card_field(card, "metrics.validation", dict, folder)
    except ArtifactError as exc:
        return {"malformed": str(exc)}
    r2, convergence = validation.get("r2"), validation.get("cascade_convergence")
    if not (r2 is None or isinstance(r2, (int, float))) or not isinstance(convergence, (int, float)):
        return {"malformed": f"{folder / 'card.json'}: metrics.validation holds {validation!r}"}
    return {"created": created, "dataset": dataset, "config": config, "val_r2": r2, "cascade_convergence": convergence}


def _listing_row(entry: dict) -> tuple[str, ...]:
    """created, dataset, config, val R^2, cascade of a `_listing`; a malformed card says so in its row."""
    if "malformed" in entry:
        return ("[red]malformed card[/red]", entry["malformed"], "", "", "")
    return (
        entry["created"][:16],
        entry["dataset"][:8],
        entry["config"],
        _number(entry["val_r2"], ".6f"),
        f"{entry['cascade_convergence']:.2%}",
    )


@main.command()
@click.argument("version")
@click.option("--json", "as_json", is_flag=True, help="The whole model card as JSON.")
@registry_option
@reported
def show(version, as_json, registry_dir) -> None:
    """The model card of VERSION (a version, unique prefix or alias such as `champion`)."""
    card = PoseNetwork(WritableRegistry(registry_dir).resolve(version)).card
    if as_json:
        click.echo(json.dumps(card, indent=2, sort_keys=True))
        return
    arch = card["architecture"]
    wide_console().print(
        f"[bold]{card['version']}[/bold]  created {card['created']}, code {card['code_version']}\n"
        f"network 10-{'-'.join(map(str, arch['hidden']))}-3, {arch['activation']}, {arch['normalisation']}; "
        f"robot {card['robot']['name']} ({card['robot']['content_hash'][:12]}); dataset {card['dataset']['id'][:16]} "
        f"({card['dataset']['recipe']}); config {card['config']['name']}"
    )
    _print_metrics(card["metrics"], "metrics", wide_console())


@main.command()
@click.argument("version")
@registry_option
@json_option
@reported
def promote(version, registry_dir, as_json) -> None:
    """Make VERSION the champion (the alias moves atomically). Refused, with nothing changed, when the champion moved
    between this command reading it and taking the registry's lock (another promotion won), or when the registry is busy."""
    registry = WritableRegistry(registry_dir)
    PoseNetwork(registry.resolve(version))
    before = registry.aliases().get("champion")
    with registry.locked(timeout_s=PROMOTE_WAIT_S):
        chosen = registry.move_alias("champion", version, expected=before)
    console.print(f"champion is now {chosen} (was {before or 'unset'})")
    if as_json:
        print_json({"champion": chosen, "previous": before})


@main.command()
@click.argument("version")
@click.option("--dataset", help="Dataset version id to evaluate on.")
@click.option("--split", type=click.Choice(SPLITS), default="test", show_default=True)
@click.option(
    "--paper-txt",
    "paper_txt",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="A 13-column paper text file to evaluate on instead.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON.")
@robot_option
@store_option
@registry_option
@reported
def evaluate(version, dataset, split, paper_txt, as_json, robot_path, store_dir, registry_dir) -> None:
    """The evaluation report of VERSION, network alone and cascade, on a dataset split or a paper text file (the
    model card's and `replay evaluate`'s format)."""
    if (dataset is None) == (paper_txt is None):
        raise click.UsageError("give exactly one of --dataset or --paper-txt")
    network = PoseNetwork(WritableRegistry(registry_dir).resolve(version))
    estimator = CascadeEstimator(Robot.from_yaml(robot_path), network)
    samples = text_arrays(paper_txt) if paper_txt else split_for_robot(Store(store_dir), dataset, split, network.robot_hash)
    report = evaluate_estimator(estimator, samples.q, samples.poses)
    if as_json:
        click.echo(json.dumps(report, indent=2, sort_keys=True))
        return
    source = paper_txt.name if paper_txt else f"{dataset[:12]} {split}"
    _print_metrics({source: report}, f"model {network.version}", wide_console())


@main.command()
@click.option(
    "--config",
    "config_path",
    type=ConfigFile("retrain"),
    default="nightly",
    show_default=True,
    help="Retraining config: a file or a packaged name (configs/retrain/*.yaml).",
)
@logs_option
@click.option("--progress/--no-progress", default=False, show_default=True, help="Progress bar (off for schedulers).")
@click.option("--strict", is_flag=True, help="Refuse a new log that cannot be used, or a damaged one, instead of skipping it.")
@store_option
@registry_option
@json_option
@reported
def retrain(config_path, log_dir, progress, strict, store_dir, registry_dir, as_json) -> None:
    """The scheduled job: new field logs -> new dataset -> challenger -> gates -> promotion.

    Exits 0 with one line when there is nothing new, 0 after a run (promoted or not; the
    report says which), 1 on an error or while another run holds the registry. A new log
    that cannot be used is skipped with a warning line (named in the report), or with
    --strict refused (exit 1, nothing built)."""
    from training.retrain import load_retrain_config  # torch and Lightning, as in `fit`
    from training.retrain import retrain as run_retrain

    config = load_retrain_config(config_path)
    outcome = run_retrain(config, store_dir, registry_dir, progress=progress, log_dir=log_dir, strict=strict)
    for path, reason in outcome.skipped.items():
        click.echo(f"warning: skipped {path}: {reason}", err=True)
    if as_json:
        paths = [str(path) for path in outcome.paths]
        print_json({"message": outcome.message, "report": outcome.report, "paths": paths, "skipped": outcome.skipped})
        return
    click.echo(outcome.message)
    for path in outcome.paths:
        click.echo(f"report: {path}")


def _number(value: float | None, spec: str) -> str:
    return "undefined" if value is None else format(value, spec)


def _print_metrics(metrics: dict, title: str, out: Console = console) -> None:
    """Reports by split (train, validation, test first), in the table `replay evaluate` prints too."""
    table = Table(*REPORT_COLUMNS, title=title)
    order = {name: k for k, name in enumerate(SPLITS)}
    for split, report in sorted(metrics.items(), key=lambda item: order.get(item[0], len(SPLITS))):
        for row in report_rows(split, report):
            table.add_row(*row)
    out.print(table)
