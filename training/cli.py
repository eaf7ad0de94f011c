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
from training.history import History, Move, read_history
from training.registry import WritableRegistry
from training.stopping import stopped_summary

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
            registry.set_alias("champion", result.version, Move("training fit --promote"))
    _print_metrics(result.metrics, f"model {result.version} ({stopped_summary(result.training)}, {result.seconds:.0f} s)")
    if result.training["stopped"] == "max_minutes":
        console.print(
            f"warning: the time cap (trainer.max_minutes {config.trainer.max_minutes:g}) stopped training after "
            f"{result.epochs} of {config.trainer.max_epochs} epochs: the same config and dataset can give another "
            "version on a faster, slower or busier machine",
            markup=False,
            highlight=False,
        )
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
                "stopped": result.training["stopped"],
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
@click.option("--reason", help="Why, in a few words, for the history (`training history`).")
@registry_option
@json_option
@reported
def promote(version, reason, registry_dir, as_json) -> None:
    """Make VERSION the champion (the alias moves atomically; the move is recorded in the history). Refused, with
    nothing changed, when the champion moved between this command reading it and taking the registry's lock (another
    promotion won), or when the registry is busy."""
    registry = WritableRegistry(registry_dir)
    PoseNetwork(registry.resolve(version))
    before = registry.aliases().get("champion")
    with registry.locked(timeout_s=PROMOTE_WAIT_S):
        chosen = registry.move_alias("champion", version, expected=before, move=Move("training promote", reason))
    console.print(f"champion is now {chosen} (was {before or 'unset'})")
    if as_json:
        print_json({"champion": chosen, "previous": before})


@main.command()
@click.option("--to", "target", help="Make this version (or unique prefix) the champion instead of the previous one.")
@click.option("--reason", help="Why, in a few words, for the history (`training history`).")
@registry_option
@json_option
@reported
def rollback(target, reason, registry_dir, as_json) -> None:
    """Put back the champion that the current one replaced (from the history), or the version given with --to, once it
    loads and verifies (card, file hashes, weights, the champion's robot); recorded in the history. A second rollback
    undoes the first. Refused, with nothing changed, when no earlier champion is recorded or the champion moved meanwhile."""
    registry = WritableRegistry(registry_dir)
    before = registry.aliases().get("champion")
    history = read_history(registry.root)
    _warn(history.problems)
    folder = registry.resolve(target or _previous_champion(history, before))
    if folder.name == before:
        raise click.ClickException(f"{folder.name} is the champion already; nothing changed")
    network = PoseNetwork(folder)
    if before is not None and network.robot_hash != PoseNetwork(registry.resolve(before)).robot_hash:
        raise click.ClickException(
            f"{folder.name} was trained for another robot config than the champion {before}; nothing changed"
        )
    with registry.locked(timeout_s=PROMOTE_WAIT_S):
        chosen = registry.move_alias("champion", folder.name, expected=before, move=Move("training rollback", reason))
    console.print(f"champion is now {chosen} (rolled back from {before or 'unset'})")
    if as_json:
        print_json({"champion": chosen, "previous": before})


def _previous_champion(history: History, champion: str | None) -> str:
    """The champion that `champion` replaced according to the history; refused when there is none to go back to."""
    if champion is None:
        raise click.ClickException(f"{history.path.parent}: there is no champion to roll back; nothing changed")
    previous = history.previous("champion", champion)
    if previous is None:
        raise click.ClickException(
            f"{history.path}: no champion before {champion} is recorded; name one with --to VERSION; nothing changed"
        )
    return previous


@main.command("history")
@registry_option
@json_option
@reported
def show_history(registry_dir, as_json) -> None:
    """Every recorded move of an alias, oldest first: when (UTC), the version and the one before, the command and the
    user that moved it, the reason given and the gates that justified it. A damaged line is named in a warning."""
    registry = WritableRegistry(registry_dir)
    history = read_history(registry.root)
    _warn(history.problems)
    champion, last = registry.aliases().get("champion"), history.last("champion")
    if last is not None and last["version"] != champion:
        _warn(
            [
                f"{registry.root / 'aliases.json'}: the champion is {champion or 'unset'}, but the last move recorded in "
                f"{history.path} (line {last['line']}) put it on {last['version']}"
            ]
        )
    if as_json:
        print_json({"path": str(history.path), "moves": history.moves, "problems": history.problems})
        return
    if not history.moves:
        console.print(f"no moves recorded in {history.path}")
        return
    table = Table("time (UTC)", "alias", "version", "previous", "command", "user", "reason", "gates")
    for move in history.moves:
        previous = move["previous"] or "unset"
        table.add_row(
            move["time"][:19],
            move["alias"],
            move["version"],
            previous,
            move["command"],
            move["user"],
            move["reason"] or "",
            _gates(move["gates"]),
        )
    wide_console().print(table)


def _gates(gates: dict | None) -> str:
    """A move's gates in a cell: each gate's name and whether it passed."""
    if not gates:
        return ""
    return ", ".join(f"{name} {'passed' if isinstance(g, dict) and g.get('passed') else 'FAILED'}" for name, g in gates.items())


def _warn(problems: list[str]) -> None:
    for problem in problems:
        console.print(f"warning: {problem}", markup=False, highlight=False)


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
    "--logs",
    "logs_folder",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Folder of field logs (*.mcap, searched recursively).",
)
@click.option("--model", "version", default="champion", show_default=True, help="Version, unique prefix or alias.")
@click.option("--benchmark", help="Dataset version to compare with [default: the model's own dataset].")
@click.option("--split", type=click.Choice(SPLITS), default="test", show_default=True, help="The benchmark's split.")
@click.option("--figure", type=click.Path(dir_okay=False, path_type=Path), help="Write the figure (PNG) here.")
@robot_option
@store_option
@registry_option
@json_option
@reported
def drift(logs_folder, version, benchmark, split, figure, robot_path, store_dir, registry_dir, as_json) -> None:
    """How the samples of the logs in LOGS sit against the model's training data: the share outside each input's
    training range and far from every training sample, the network's error and the refinement's wide or global
    retries against the benchmark, per bridge and cables, and a verdict in words. A log of another robot is refused;
    one without a reference pose is skipped with a warning."""
    from training.drift import drift_figure, drift_markdown, drift_report, read_logs, training_envelope

    network = PoseNetwork(WritableRegistry(registry_dir).resolve(version))
    robot, store = Robot.from_yaml(robot_path), Store(store_dir)
    CascadeEstimator(robot, network)  # a model of another robot is refused before any log is read
    logs, skipped = read_logs(logs_folder, robot)
    for path, reason in skipped.items():
        click.echo(f"warning: skipped {path}: {reason}", err=True)
    envelope = training_envelope(store, network, robot)
    reference = split_for_robot(store, benchmark or envelope.dataset, split, network.robot_hash)
    report = drift_report(network, robot, envelope, logs, reference) | {
        "benchmark_dataset": {"dataset": benchmark or envelope.dataset, "split": split},
        "skipped_logs": skipped,
    }
    if figure:
        report["figure"] = str(drift_figure(figure, report))
    if as_json:
        print_json(report)
        return
    click.echo("\n".join(drift_markdown(report, report.get("figure"))))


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
@click.option(
    "--bootstrap",
    is_flag=True,
    help="Registry without a champion: train a first one even without new logs, gated against the benchmark alone.",
)
@store_option
@registry_option
@json_option
@reported
def retrain(config_path, log_dir, progress, strict, bootstrap, store_dir, registry_dir, as_json) -> None:
    """The scheduled job: new field logs -> new dataset -> challenger -> gates -> promotion.

    Exits 0 with one line when there is nothing new (no new logs, or the last run trained on
    exactly these logs and configs and was not promoted), 0 after a run (promoted or not; the
    report says which), 1 on an error or while another run holds the registry. A new log
    that cannot be used is skipped with a warning line (named in the report), or with
    --strict refused (exit 1, nothing built). --bootstrap gives an empty registry its first
    champion from the recipe (and any logs) alone."""
    from training.retrain import load_retrain_config  # torch and Lightning, as in `fit`
    from training.retrain import retrain as run_retrain

    config = load_retrain_config(config_path)
    outcome = run_retrain(config, store_dir, registry_dir, progress=progress, log_dir=log_dir, strict=strict, bootstrap=bootstrap)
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
