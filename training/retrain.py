"""`training retrain`: the nightly job. New field logs since the champion's dataset -> a new
dataset version -> a challenger -> gates on a frozen benchmark -> promotion or not, with a
report either way. The registry lock is held throughout; the champion alias moves last."""

from __future__ import annotations

import datetime
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from cablesquad.atomic import write_file
from cablesquad.errors import UserError
from cablesquad.jsonfile import from_json, to_json
from cablesquad.paths import logs_dir
from kinematics import yamlconfig as cfg
from kinematics.accuracy import evaluation_report
from kinematics.cascade import CascadeEstimator, CascadeResult
from kinematics.network import PoseNetwork
from kinematics.robot import Robot
from kinematics.yamlconfig import load_yaml
from pipeline.arrays import Arrays, load_split, table_arrays
from pipeline.recipe import load_recipe
from pipeline.sources import found_log_samples, readable_sha256
from pipeline.store import BuildOptions, Store
from pipeline.table import file_sha256
from training.config import load_train_config
from training.drift import LogSamples, drift_figure, drift_markdown, drift_report, joined, log_samples, training_envelope
from training.fit import export, train
from training.history import Move
from training.paired import cascade_cost, cost_gates, paired_gates
from training.registry import WritableRegistry
from training.shadow import Shadow, shadow_markdown, shadow_replay, shadow_section, write_shadow_recording
from training.stopping import stopped_summary

REPORTS = "reports"
HELD_OUT = "held-out field"  # field samples in the new dataset's validation and test splits that neither model trained on
# Policy defaults, as configs/retrain/nightly.yaml states them: the challenger's cascade may need 10% more iterations
# per sample than the champion's, and one percentage point more samples settled by the wide retry or the global search.
ITERATIONS_MARGIN = 0.1
FALLBACK_MARGIN = 0.01
SHADOW_MAX_LOGS = 3  # new logs replayed with both models for the report (two replays each)
MAX_SHADOW_LOGS = 1000


@dataclass(frozen=True, kw_only=True)
class RetrainConfig:
    """What the job watches and how it trains and judges (`configs/retrain/*.yaml`; paths
    relative to the file)."""

    name: str = cfg.string()
    logs: Path | None = cfg.path(default=None)  # None: the data home's logs folder, where `recorder record` writes
    recipe: Path = cfg.config_file("dataset")
    train: Path = cfg.config_file("train")
    robot: Path = cfg.config_file("robot")
    start: str = cfg.choice("scratch", "fine-tune")
    benchmark_recipe: Path = cfg.config_file("dataset", key="benchmark.recipe")
    benchmark_split: str = cfg.choice("validation", "test", key="benchmark.split")
    r2_tolerance: float = cfg.number(minimum=0.0, below=1.0, key="gates.r2_tolerance")
    error_margin_mm: float = cfg.number(minimum=0.0, key="gates.error_margin_mm")
    convergence_margin: float = cfg.number(minimum=0.0, below=1.0, key="gates.convergence_margin")
    iterations_margin: float = cfg.number(minimum=0.0, default=ITERATIONS_MARGIN, key="gates.iterations_margin")  # relative
    fallback_margin: float = cfg.number(minimum=0.0, below=1.0, default=FALLBACK_MARGIN, key="gates.fallback_margin")
    shadow_max_logs: int = cfg.count(
        minimum=0,
        maximum=MAX_SHADOW_LOGS,
        expected="0 (no shadow replay) or more",
        default=SHADOW_MAX_LOGS,
        key="shadow.max_logs",
    )
    field_residual_tol_mm: float | None = cfg.number(positive=True, default=None)  # expert override of the noise model's test


def load_retrain_config(path: str | Path) -> RetrainConfig:
    """Read and validate a retraining config."""
    return cfg.read(RetrainConfig, load_yaml(path))


@dataclass(frozen=True)
class Outcome:
    """What a run did: `report` is None when there was nothing new."""

    message: str
    report: dict | None = None
    paths: tuple[Path, ...] = ()
    skipped: dict[str, str] = field(default_factory=dict)  # new log: why it cannot be used


def retrain(
    config: RetrainConfig,
    store_dir: Path,
    registry_dir: Path,
    *,
    progress: bool = True,
    log_dir: Path,
    strict: bool = False,
    bootstrap: bool = False,
) -> Outcome:
    """One scheduled run; refuses at once (RegistryBusy) while another run holds the registry. A new log that
    cannot be used is skipped and named in the outcome and the report, or with `strict` refused before anything is built.
    `bootstrap`, for a registry without a champion only: train even without new logs (on the recipe and the logs there
    are), gated against the benchmark alone."""
    registry, store = WritableRegistry(registry_dir), Store(store_dir)
    with registry.locked(wait=False):
        champion = registry.aliases().get("champion")
        if bootstrap and champion is not None:
            raise UserError(f"{registry.root} has a champion ({champion}); --bootstrap is for a registry without one")
        known = _champion_inputs(registry, store, champion)
        folder = config.logs or logs_dir()
        if config.logs is not None and not folder.is_dir():
            raise UserError(f"log folder {folder} does not exist")
        logs = sorted(folder.glob("**/*.mcap"))
        digests = {p: readable_sha256(p) for p in logs}
        fresh = [p for p in logs if digests[p] not in known]
        if not fresh and not bootstrap:
            return Outcome(_nothing_new(logs, folder, champion))
        inputs = _inputs_key(config, sorted(digests.values()), champion)
        repeated = _repeated_run(registry.root / REPORTS, inputs)
        if repeated:
            return Outcome(repeated)
        recipe = load_recipe(config.recipe)
        skipped = _unusable(fresh, recipe.robot(), strict)
        fresh = [p for p in fresh if str(p) not in skipped]
        if skipped and not fresh and not bootstrap:
            return Outcome(f"nothing new usable: {len(skipped)} new logs in {folder}, all skipped", skipped=skipped)
        robot = Robot.from_yaml(config.robot)
        dataset, _ = store.build(recipe, BuildOptions(logs=tuple(logs), found_logs=frozenset(logs), strict=strict))
        benchmark, _ = store.build(load_recipe(config.benchmark_recipe), BuildOptions())
        start = registry.resolve(champion) if champion and config.start == "fine-tune" else None
        trained = train(
            load_train_config(config.train), robot, store_dir, dataset["id"], log_dir=log_dir, progress=progress, init_from=start
        )
        evaluation = {"benchmark": load_split(store, benchmark["id"], config.benchmark_split)}
        new_logs = _new_log_samples(store, dataset["id"], fresh)
        if new_logs:
            evaluation["new logs"] = joined(new_logs)
        held_out = _held_out_field(store, dataset["id"], registry.resolve(champion)) if champion else None
        if held_out is not None:
            evaluation[HELD_OUT] = held_out
        report: dict = {"drift": None}
        estimates: dict[str, dict[str, CascadeResult]] = {}

        def write(folder: Path) -> str:
            version, metrics = export(trained, folder)
            judged, found = _judge(config, robot, folder, registry.resolve(champion) if champion else None, evaluation)
            report.update(judged | {"challenger": version, "challenger_metrics": metrics})
            estimates.update(found)
            return version

        registry.add(write)
        if new_logs and champion:
            report["drift"] = _drift(robot, store, registry.resolve(champion), new_logs, evaluation["benchmark"], estimates)
        shadow = None
        if champion:
            models = {"champion": registry.resolve(champion), "challenger": registry.resolve(report["challenger"])}
            shadow = shadow_replay(fresh, robot, models, residual_tol=_field_tolerance(config), max_logs=config.shadow_max_logs)
        report["shadow"] = None if shadow is None else shadow_section(shadow)
        report.update(
            {
                "run": config.name,
                "created": _now(),
                "champion_before": champion,
                "dataset": dataset["id"],
                "benchmark": {"dataset": benchmark["id"], "split": config.benchmark_split},
                "new_logs": [str(p) for p in fresh],
                "skipped_logs": skipped,
                "start": config.start if start else "scratch",
                "bootstrap": bootstrap,
                "inputs": inputs,
                "training": trained.card["training"],
            }
        )
        if report["promoted"]:
            move = Move(f"training retrain (config {config.name})", "every gate passed", report["gates"])
            registry.set_alias("champion", report["challenger"], move)
        paths = _write_report(registry.root / REPORTS, report, robot, shadow)
    verdict = "promoted" if report["promoted"] else "not promoted"
    also = f", {len(skipped)} skipped" if skipped else ""
    return Outcome(f"challenger {report['challenger']} {verdict} ({len(fresh)} new logs{also})", report, paths, skipped)


def _nothing_new(logs: list[Path], folder: Path, champion: str | None) -> str:
    """The one line of a run without new logs (without a champion every log is new, so there are none): without a
    champion, how to get a first one."""
    if champion is None:
        return f"nothing new: no logs in {folder} and no champion yet; `training retrain --bootstrap` trains a first one"
    return f"nothing new: {len(logs)} logs in {folder}, all in the champion's dataset"


def _inputs_key(config: RetrainConfig, log_digests: list[str], champion: str | None) -> str:
    """sha256 of what decides a run's challenger: the logs, the retraining config's recipe, training config, robot and
    benchmark files, how it starts, and the champion it is judged against."""
    files = [config.recipe, config.train, config.robot, config.benchmark_recipe]
    key = {"logs": log_digests, "files": [file_sha256(p) for p in files], "start": config.start, "champion": champion}
    return hashlib.sha256(to_json(key).encode()).hexdigest()


def _repeated_run(reports: Path, inputs: str) -> str | None:
    """The line to print when the latest report is of a run on exactly these inputs whose challenger was not promoted
    (training again would give the same challenger and the same verdict); None otherwise."""
    latest = max(reports.glob("retrain-*.json"), default=None)
    if latest is None:
        return None
    try:
        report = from_json(latest.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(report, dict) or report.get("inputs") != inputs or report.get("promoted") is not False:
        return None
    return (
        f"nothing new: the last run ({latest.with_suffix('.md')}) trained on these same logs and configs, and its "
        f"challenger {report.get('challenger')} was not promoted"
    )


def _unusable(fresh: list[Path], robot: Robot, strict: bool) -> dict[str, str]:
    """Why each new log that gives no sample cannot be used (not a log, foreign, of another robot, no reference pose),
    found before anything is built; `strict` refuses the first one (and a damaged log) instead."""
    lineage = [found_log_samples(p, robot, BuildOptions.max_gap_s, strict).lineage for p in fresh]
    return {entry["path"]: entry["skipped"] for entry in lineage if "skipped" in entry}


def _champion_inputs(registry: WritableRegistry, store: Store, champion: str | None) -> set[str]:
    """sha256 of every log in the champion's dataset (none without a champion)."""
    if champion is None:
        return set()
    dataset = PoseNetwork(registry.resolve(champion)).card["dataset"]["id"]
    return {entry["sha256"] for entry in store.manifest(dataset)["inputs"] if entry.get("kind") == "log"}


def _new_log_samples(store: Store, dataset: str, fresh: list[Path]) -> list[LogSamples]:
    """Every sample of each new log in the new dataset (all splits: each log sits in one), with where it was recorded;
    a log none of whose samples made it into the dataset is left out."""
    table = store.table(dataset)
    found = [(p, table.filter(pc.equal(table.column("group"), f"log-{file_sha256(p)[:16]}"))) for p in fresh]
    return [log_samples(p, table_arrays(rows, f"the samples of {p}")) for p, rows in found if rows.num_rows]


def _held_out_field(store: Store, dataset: str, champion: Path) -> Arrays | None:
    """The new dataset's field samples in validation and test from logs the champion's train split does not hold, so
    that neither model trained on them; None when there are none, or the champion's dataset is not in the store."""
    try:
        seen = store.table(PoseNetwork(champion).card["dataset"]["id"], "train").column("group").unique()
    except UserError:
        return None
    table = pa.concat_tables([store.table(dataset, split) for split in ("validation", "test")])
    field = pc.equal(table.column("source"), "field")
    held = table.filter(pc.and_(field, pc.invert(pc.is_in(table.column("group"), value_set=seen))))
    return table_arrays(held, "the held-out field samples") if held.num_rows else None


def _drift(
    robot: Robot, store: Store, champion: Path, logs: list[LogSamples], benchmark: Arrays, estimates: dict[str, dict]
) -> dict:
    """How the new logs' samples sit against the champion's training data (training.drift), from the champion's
    estimates the gates made, or why that cannot be measured (its dataset is not in the store)."""
    network = PoseNetwork(champion)
    try:
        envelope = training_envelope(store, network, robot)
    except UserError as exc:  # a champion trained on a dataset of another store: the run goes on without drift
        return {"unavailable": str(exc)}
    found = (estimates["new logs"]["champion"], estimates["benchmark"]["champion"])
    return drift_report(network, robot, envelope, logs, benchmark, estimates=found)


def _judge(
    config: RetrainConfig, robot: Robot, challenger: Path, champion: Path | None, evaluation: dict[str, Arrays]
) -> tuple[dict, dict[str, dict[str, CascadeResult]]]:
    """Metrics of both models on the benchmark (exact lengths) and on the field samples (measured lengths: a refined
    pose is trusted when it passes the robot file's noise model's test, or, with `field_residual_tol_mm`, below that
    RMS residual), and the gates; and the estimates, by set and model."""
    results: dict[str, dict] = {}
    estimates: dict[str, dict] = {}
    for name, samples in evaluation.items():
        tolerance = None if name == "benchmark" else _field_tolerance(config)
        results[name], estimates[name] = {"challenger": None, "champion": None}, {}
        for label, folder in {"challenger": challenger, "champion": champion}.items():
            if folder is not None:
                found = CascadeEstimator(robot, PoseNetwork(folder), residual_tol=tolerance).estimate(samples.q)
                results[name][label] = evaluation_report(samples.poses, found.guesses, found) | {
                    "cascade_cost": cascade_cost(found)
                }
                estimates[name][label] = found
    bench = results["benchmark"]
    nonfinite = sum(r["challenger"]["nonfinite_predictions"] for r in results.values())
    gates = {
        "no_nans": {"passed": nonfinite == 0, "value": f"{nonfinite} non-finite predictions"},
        "cascade_convergence_100": {
            "passed": bench["challenger"]["cascade_convergence"] == 1.0,
            "value": bench["challenger"]["cascade_convergence"],
        },
    }
    if bench["champion"] is not None:
        ours, theirs = bench["challenger"]["r2"], bench["champion"]["r2"]
        floor = None if theirs is None else theirs - config.r2_tolerance
        passed = ours is not None and (floor is None or ours >= floor)
        gates["r2_not_worse"] = {"passed": passed, "value": ours, "threshold": floor, "tolerance": config.r2_tolerance}
        for name in (n for n in ("benchmark", HELD_OUT) if n in estimates):
            pair = estimates[name]
            margins = {"error_margin_mm": config.error_margin_mm, "convergence_margin": config.convergence_margin}
            gates |= paired_gates(name, evaluation[name].poses, pair["challenger"], pair["champion"], **margins)
            costs = {"iterations_margin": config.iterations_margin, "fallback_margin": config.fallback_margin}
            gates |= cost_gates(name, pair["challenger"], pair["champion"], **costs)
    failed = next((name for name, g in gates.items() if not g["passed"]), None)
    judged = {"evaluation": results, "gates": gates, "promoted": failed is None, "decided_by": failed or "every gate passed"}
    return judged, estimates


def _field_tolerance(config: RetrainConfig) -> float | None:
    """The RMS residual (m) below which a refined field pose is trusted, where the config overrides the noise model's
    test (None: the test)."""
    return None if config.field_residual_tol_mm is None else config.field_residual_tol_mm * 1e-3


def _number(value: float | None, spec: str) -> str:
    return "undefined" if value is None else format(value, spec)


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def _write_report(folder: Path, report: dict, robot: Robot, shadow: Shadow | None) -> tuple[Path, Path]:
    """The report as JSON and Markdown, with the drift figure and the shadow replay's recording beside them."""
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"retrain-{report['created'].replace(':', '')}-{report['challenger']}"
    if report["drift"] is not None and "verdict" in report["drift"]:
        figure = drift_figure(stem.parent / f"{stem.name}-drift.png", report["drift"])
        report["drift"]["figure"] = figure.name
    if shadow is not None:
        recording = write_shadow_recording(stem.parent / f"{stem.name}-shadow.rrd", robot, shadow) if shadow.replays else None
        report["shadow"]["recording"] = None if recording is None else recording.name
    write_file(stem.with_suffix(".json"), to_json(report))
    write_file(stem.with_suffix(".md"), _markdown(report))
    return stem.with_suffix(".md"), stem.with_suffix(".json")


def _markdown(report: dict) -> str:
    lines = [
        f"# Retraining run {report['run']}, {report['created']}",
        "",
        f"Challenger **{report['challenger']}** ({report['start']}) trained on dataset `{report['dataset'][:16]}`; "
        f"champion before: {report['champion_before'] or 'none'}"
        + (" (a first champion: gated against the benchmark alone)" if report["champion_before"] is None else "")
        + f". **{'Promoted' if report['promoted'] else 'Not promoted'}.**",
        "",
        f"Training: {stopped_summary(report['training'])} ({report['training']['seconds']:.0f} s)"
        + (
            "; the time cap decided where it stopped, so the same inputs can give another version on another machine."
            if report["training"]["stopped"] == "max_minutes"
            else "."
        ),
        "",
        f"New logs ({len(report['new_logs'])}):",
        *[f"- `{p}`" for p in report["new_logs"]],
        "",
        *(
            [
                f"New logs skipped ({len(report['skipped_logs'])}):",
                *[f"- `{p}`: {why}" for p, why in report["skipped_logs"].items()],
                "",
            ]
            if report["skipped_logs"]
            else []
        ),
        "Network alone: R^2 and max |error| per axis; cascade: convergence rate. R^2 is undefined where a pose "
        "axis does not vary (a field run at constant phi); the errors are what count there.",
        "",
        "Cascade's cost: mean iterations per sample, and the share of samples settled by the wide retry or the "
        "global search (wide/global).",
        "",
        "| evaluated on | model | samples | R^2 | max x err (mm) | max y err (mm) | max phi err (deg) | cascade "
        "| iterations | wide/global |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, models in report["evaluation"].items():
        for model, m in models.items():
            if m is not None:
                axes = " | ".join(_number(m["axes"][a]["error_max"], ".3g") for a in ("x", "y", "phi"))
                r2, cost = _number(m["r2"], ".6f"), m["cascade_cost"]
                lines.append(
                    f"| {name} | {model} | {m['samples']:,} | {r2} | {axes} | {m['cascade_convergence']:.2%} "
                    f"| {cost['iterations_mean']:.3g} | {cost['fallback_share']:.2%} |"
                )
    lines += ["", "| gate | passed | value |", "| --- | --- | --- |"]
    lines += [f"| {name} | {'yes' if g['passed'] else 'NO'} | {g['value']} |" for name, g in report["gates"].items()]
    decided = report["decided_by"]
    lines += [
        "",
        f"Decided by: {decided}" + ("." if decided not in report["gates"] else f" ({report['gates'][decided]['value']})."),
    ]
    if report["champion_before"] is not None and HELD_OUT not in report["evaluation"]:
        lines += ["", "No held-out field samples: every field log of the new dataset is in its train split or the champion's."]
    if report["drift"] is not None and "verdict" in report["drift"]:
        lines += ["", *drift_markdown(report["drift"], report["drift"]["figure"])]
    elif report["drift"] is not None:
        lines += ["", "## Drift and coverage", "", f"Not measured: {report['drift']['unavailable']}."]
    recording = None if report["shadow"] is None else report["shadow"]["recording"]
    lines += ["", *shadow_markdown(report["shadow"], recording)]
    return "\n".join(lines) + "\n"
