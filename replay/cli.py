"""`replay`: the cascaded estimator over logs and datasets, audited in Rerun and in reports."""

from __future__ import annotations

import contextlib
import functools
import json
import time
from pathlib import Path
from typing import cast

import click
import numpy as np
from rich.markup import escape
from rich.table import Table

from cablesquad.atomic import replace_folder, require_writable, staged_folder, writing_to
from cablesquad.cli import (
    CONTEXT_SETTINGS,
    home_folder_option,
    json_option,
    print_json,
    reported,
    robot_file_option,
    wide_console,
)
from cablesquad.errors import UserError
from cablesquad.jsonfile import from_json
from cablesquad.paths import datasets_dir, models_dir, replays_dir
from cablesquad.splits import SPLITS
from kinematics.accuracy import AXES, REPORT_COLUMNS, UNITS, evaluation_report, report_rows
from kinematics.cascade import CascadeEstimator
from kinematics.network import PoseNetwork
from kinematics.registry import ModelRegistry
from kinematics.robot import Robot
from pipeline.arrays import split_for_robot, text_arrays
from pipeline.store import Store
from recorder.info import log_files
from recorder.windows import WINDOW_S
from replay.figure import error_figure
from replay.outputs import EstimatesWriter, SamplesWriter, summary, write_parquet, write_summary
from replay.paper import TABLE_4_COLUMNS, paper_experiment, table_4_rows
from replay.parallel import each_log
from replay.results import Digests, as_replay
from replay.run import SOLVES, ReplayError, WindowedReplay
from replay.view import RecordingWriter, open_viewer

console = wide_console(stderr=True)
OUTPUTS = {  # label: file name, of the outputs of one log's replay
    "recording": "replay.rrd",
    "estimates": "estimates.mcap",
    "samples": "samples.parquet",
    "figure": "errors.png",
    "summary": "summary.json",
}

model_option = click.option(
    "--model", "model", default="champion", show_default=True, help="Model version, unique prefix or alias in the registry."
)
registry_option = home_folder_option("--registry", "registry_dir", models_dir, "Model registry folder.")
store_option = home_folder_option("--store", "store_dir", datasets_dir, "Dataset store folder.")
robot_option = robot_file_option("robot_path", "Robot config (the log's and the model's; a file or a packaged name).")
POSITIVE = click.FloatRange(0.0, min_open=True)
ACCEPTANCE_OPTIONS = (
    click.option("--length-noise-mm", type=POSITIVE, help="Cable length noise, 1 sigma [the robot file's noise model]."),
    click.option("--anchor-noise-mm", type=POSITIVE, help="Anchor position noise, 1 sigma [the robot file's]."),
    click.option("--inclination-noise-deg", type=POSITIVE, help="Stay cable inclination noise, 1 sigma [the robot file's]."),
    click.option(
        "--timing-noise-ms",
        type=click.FloatRange(0.0),
        help="How well the log's streams are aligned in time, 1 sigma [the robot file's, else 0.5].",
    ),
    click.option(
        "--false-alarm",
        type=click.FloatRange(0.0, 0.5, min_open=True, max_open=True),
        help="Probability that the acceptance test refuses a correct pose [1e-4].",
    ),
    click.option(
        "--residual-tol-mm",
        type=POSITIVE,
        help="Expert override: trust a pose below this RMS length residual instead of the statistical test.",
    ),
    click.option("--max-solve-ms", type=POSITIVE, help="Cap on one sample's solve; a sample cut short is not converged."),
)
ACCEPTANCE = (
    "length_noise_mm",
    "anchor_noise_mm",
    "inclination_noise_deg",
    "timing_noise_ms",
    "false_alarm",
    "residual_tol_mm",
    "max_solve_ms",
)


def acceptance_options(solve_cap: bool):
    """The noise model, its test and (for one-at-a-time solves) the solve cap, gathered into one
    `acceptance` argument."""
    count = len(ACCEPTANCE) if solve_cap else len(ACCEPTANCE) - 1

    def decorate(command):
        @functools.wraps(command)
        def wrapper(*args, **kwargs):
            return command(*args, acceptance={k: kwargs.pop(k) for k in ACCEPTANCE[:count]}, **kwargs)

        for option in reversed(ACCEPTANCE_OPTIONS[:count]):
            wrapper = option(wrapper)
        return wrapper

    return decorate


def _estimator(robot_path: Path, registry_dir: Path, model: str, acceptance: dict) -> CascadeEstimator:
    """The estimator with the robot file's noise model, as overridden on the command line."""
    network = PoseNetwork(ModelRegistry(registry_dir).resolve(model))
    robot = Robot.from_yaml(robot_path)
    noise = robot.noise.with_changes(
        length_m=_scaled(acceptance["length_noise_mm"], 1e-3),
        anchor_m=_scaled(acceptance["anchor_noise_mm"], 1e-3),
        inclination_rad=_scaled(acceptance["inclination_noise_deg"], np.pi / 180),
        timing_s=_scaled(acceptance["timing_noise_ms"], 1e-3),
        false_alarm=acceptance["false_alarm"],
    )
    return CascadeEstimator(
        robot,
        network,
        noise=noise,
        residual_tol=_scaled(acceptance["residual_tol_mm"], 1e-3),
        max_solve_s=_scaled(acceptance.get("max_solve_ms"), 1e-3),
    )


def _scaled(value: float | None, factor: float) -> float | None:
    return None if value is None else value * factor


@click.group(context_settings=CONTEXT_SETTINGS)
def main() -> None:
    """The cascaded estimator over logs, audited in Rerun."""


@main.command()
@click.argument("logs", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@model_option
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    help="Output folder [$CABLESQUAD_HOME/replays/<log name>]; with several logs, the folder of one subfolder per log "
    "[$CABLESQUAD_HOME/replays].",
)
@click.option(
    "--solve",
    type=click.Choice(SOLVES),
    default="batch",
    show_default=True,
    help="batch: every sample of the log refined together, vectorised; stream: one at a time in order, as the control "
    "loop runs them, each solve timed. The verdicts and poses are the same; batch is many times faster.",
)
@click.option(
    "--warm-start/--no-warm-start",
    default=None,
    help="With --solve stream: start each solve from the previous pose (the network's guess when that fails) "
    "[default: warm start].",
)
@click.option("--baseline", is_flag=True, help="Also run the random-start Newton-Raphson baseline.")
@click.option("--max-gap", default=0.25, show_default=True, help="Longest encoder gap (s) interpolated across.")
@click.option(
    "--window-s",
    default=WINDOW_S,
    show_default=True,
    type=click.FloatRange(0.0, min_open=True),
    help="Seconds of log read, synchronised, estimated and written at a time, so a long log is held a window at a "
    "time (the samples, verdicts and suspect cables are the same for any window).",
)
@click.option("--strict", is_flag=True, help="With several logs: stop at the first that cannot be replayed, writing none.")
@click.option(
    "--workers",
    default=1,
    show_default=True,
    type=click.IntRange(min=1),
    help="With several logs: replay this many at once, each in its own process (a core each).",
)
@click.option("--spawn", is_flag=True, help="Open the Rerun viewer on the recording.")
@click.option("--serve", is_flag=True, help="Serve the recording in the web viewer on 127.0.0.1 until Ctrl-C.")
@acceptance_options(solve_cap=True)
@robot_option
@registry_option
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="Print summary.json with the output paths as JSON (for several logs, a list: each summary, or the log and why"
    " it was skipped); progress and warnings stay on stderr.",
)
@reported
def run(
    logs,
    model,
    out_dir,
    solve,
    warm_start,
    baseline,
    max_gap,
    window_s,
    strict,
    workers,
    spawn,
    serve,
    acceptance,
    robot_path,
    registry_dir,
    as_json,
) -> None:
    """Replay LOG through the network alone and the cascade; write .rrd, MCAP, Parquet, summary and figure. Several
    LOGs (or a FOLDER of them) are replayed one by one into subfolders of --out named by each log, a bad one skipped."""
    estimator = _estimator(robot_path, registry_dir, model, acceptance)
    if warm_start is not None and solve != "stream":
        raise UserError("--warm-start and --no-warm-start choose the start of each solve in --solve stream")
    options = {
        "solve": solve,
        "warm_start": warm_start is not False,
        "baseline": baseline,
        "max_gap_s": max_gap,
        "window_s": window_s,
    }
    if len(logs) == 1 and not logs[0].is_dir():
        _run_one(logs[0], out_dir or replays_dir() / logs[0].stem, estimator, options, spawn, serve, as_json)
        return
    if spawn or serve:
        raise UserError("--spawn and --serve open one recording: give one log")
    _run_many(_distinct_stems(log_files(logs)), out_dir or replays_dir(), estimator, options, strict, workers, as_json)


def _run_one(
    log: Path, out_dir: Path, estimator: CascadeEstimator, options: dict, spawn: bool, serve: bool, as_json: bool
) -> None:
    """One log replayed into `out_dir`, its summary printed (or its summary.json, with the paths, as JSON), the
    recording opened when asked."""
    out_dir = _writable_out(out_dir)
    started = time.perf_counter()
    replay = WindowedReplay(log, estimator.robot, estimator, **options)
    with console.status(f"replaying {log.name}"):
        paths = _write_outputs(out_dir, functools.partial(_replay_outputs, replay=replay, log=log, estimator=estimator))
    _print_warnings(replay.warnings)
    report = _written_summary(paths)
    if as_json:
        print_json(report | {"paths": {label: str(path) for label, path in paths.items()}})
    else:
        took = f"{report['samples']:,} samples in {time.perf_counter() - started:.1f} s"
        _print_summary(report, f"{log.name}: model {estimator.network.version}, {took}")
    for label, path in paths.items():
        console.print(f"{label:>10}: {path}")
    console.print(f"open the recording with: rerun {paths['recording']}")
    _view(paths["recording"], spawn, serve)


def _written_summary(paths: dict[str, Path]) -> dict:
    """summary.json's content, as a replay wrote it."""
    return cast(dict, from_json(paths["summary"].read_text()))


def _print_warnings(notes: list[str]) -> None:
    for note in notes:
        console.print(f"[yellow]warning[/yellow]: {escape(note)}")


def _replay_outputs(folder: Path, replay: WindowedReplay, log: Path, estimator: CascadeEstimator) -> dict[str, Path]:
    """Every output of one log's replay written into `folder` as the log is replayed, window by window; the summary
    (summary.json: the whole log's, with the log, the model and the log's warnings) and the figure at the end."""
    robot, run = estimator.robot, {"log": str(log), "model": estimator.network.version}
    paths = {label: folder / name for label, name in OUTPUTS.items()}
    digests = Digests()
    with (
        RecordingWriter(paths["recording"], robot, replay.name) as recording,
        EstimatesWriter(paths["estimates"], robot, replay.robot_yaml, run) as estimates,
        SamplesWriter(paths["samples"]) as samples,
    ):
        for result in replay.results():
            recording.write(result)
            estimates.write(result)
            samples.write(result)
            digests.add(result)
        whole = digests.joined()
        recording.finish(whole)
    error_figure(paths["figure"], whole)
    write_summary(paths["summary"], summary(whole) | run | {"warnings": replay.warnings})
    return paths


def _distinct_stems(logs: list[Path]) -> list[Path]:
    """`logs`, refused when two share a name: each is written to the subfolder named by its stem."""
    seen: dict[str, Path] = {}
    for log in logs:
        if log.stem in seen:
            raise UserError(f"{seen[log.stem]} and {log} would both be written to {log.stem}/: replay them separately")
        seen[log.stem] = log
    return logs


def _run_many(
    logs: list[Path], out_root: Path, estimator: CascadeEstimator, options: dict, strict: bool, workers: int, as_json: bool
) -> None:
    """Each log replayed into `out_root/<stem>`, a table of all at the end (or, as JSON, a list of each log's summary or
    why it was skipped); exit 1 only when none could be replayed.
    With `strict` every output is staged and moved into place only once all logs are replayed, so a bad log leaves none."""
    out_root = out_root.resolve()
    require_writable(out_root)
    if strict:
        with writing_to(out_root), staged_folder(out_root.parent) as staging:
            rows = _replay_each(logs, estimator, options, strict, workers, functools.partial(_write_staged, staging))
            out_root.mkdir(exist_ok=True)
            for log in rows:
                replace_folder(staging / log.stem, out_root / log.stem)
    else:
        rows = _replay_each(logs, estimator, options, strict, workers, functools.partial(_write_into, out_root))
    if as_json:
        print_json([{"log": str(log), "skipped": row} if isinstance(row, str) else row for log, row in rows.items()])
    else:
        _print_batch(rows, estimator.network.version)
    if all(isinstance(row, str) for row in rows.values()):
        raise UserError(f"none of the {len(logs)} logs could be replayed")


def _replay_each(
    logs: list[Path], estimator: CascadeEstimator, options: dict, strict: bool, workers: int, write
) -> dict[Path, dict | str]:
    """Per log its summary, written by `write(log, outputs)`, or why it was skipped, for a log skipped with a warning
    naming it and why; with `strict` such a log stops the run. `workers` logs are replayed at once."""
    rows: dict[Path, dict | str] = {}
    task = functools.partial(_replay_and_write, options=options, write=write)
    with contextlib.closing(each_log(logs, estimator, workers, task)) as replayed:
        for log, (row, notes) in replayed:
            _print_warnings(notes)
            if isinstance(row, str):
                if strict:
                    raise UserError(f"{row} (--strict: no replay written)")
                console.print(f"[yellow]warning[/yellow]: skipped {escape(str(log))}: {escape(row)}")
            else:
                console.print(f"{escape(log.name)}: {row['samples']:,} samples replayed")
            rows[log] = row
    return rows


def _replay_and_write(estimator: CascadeEstimator, log: Path, options: dict, write) -> tuple[dict | str, list[str]]:
    """One log of a batch replayed and written (in a worker process, with --workers): its summary and warnings,
    or why it cannot be replayed."""
    try:
        replay = WindowedReplay(log, estimator.robot, estimator, **options)
        paths = write(log, functools.partial(_replay_outputs, replay=replay, log=log, estimator=estimator))
    except ReplayError as exc:
        return str(exc), []
    return _written_summary(paths), replay.warnings


def _write_into(out_root: Path, log: Path, outputs) -> dict[str, Path]:
    """One log's outputs into its subfolder of `out_root`."""
    return _write_outputs(out_root / log.stem, outputs)


def _write_staged(staging: Path, log: Path, outputs) -> dict[str, Path]:
    """One log's outputs into its subfolder of the staging folder."""
    folder = staging / log.stem
    folder.mkdir()
    return outputs(folder)


def _print_batch(rows: dict[Path, dict | str], model: str) -> None:
    """One row per log: samples, the cascade's converged share and its worst error per axis, or why it was skipped."""
    table = Table("log", "samples", "converged", *(f"worst {a} ({UNITS[a]})" for a in AXES), title=f"model {model}")
    for log, row in rows.items():
        if isinstance(row, str):
            table.add_row(escape(log.name), "skipped", *["-"] * (1 + len(AXES)))
            continue
        worst = row.get("cascade") or {}
        table.add_row(
            escape(log.name),
            f"{row['samples']:,}",
            f"{row['cascade_convergence']:.2%}",
            *(f"{worst[a]['error_max']:.3g}" if a in worst else "-" for a in AXES),
        )
    wide_console().print(table)


@main.command()
@model_option
@click.option("--data", required=True, help="A paper-format text file, or a dataset id (with --store and --split).")
@click.option("--split", type=click.Choice(SPLITS), default="test", show_default=True)
@store_option
@click.option("--json", "as_json", is_flag=True, help="Print the evaluation report as JSON.")
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    help="Also write samples.parquet, summary.json (the report) and errors.png here.",
)
@acceptance_options(solve_cap=False)
@robot_option
@registry_option
@reported
def evaluate(model, data, split, store_dir, as_json, out_dir, acceptance, robot_path, registry_dir) -> None:
    """The evaluation report of the cascade on a paper text file or a dataset split, solved as one batch: the same
    report, for the same model and samples, as `training evaluate` and the model card give."""
    estimator = _estimator(robot_path, registry_dir, model, acceptance)
    if out_dir is not None:
        _writable_out(out_dir)
    path = Path(data)
    if path.is_file():
        samples, name = text_arrays(path), path.name
    else:
        samples, name = split_for_robot(Store(store_dir), data, split, estimator.network.robot_hash), f"{data[:12]}-{split}"
    cascade = estimator.estimate(samples.q)
    report = evaluation_report(samples.poses, cascade.guesses, cascade)
    if out_dir is not None:
        result = as_replay(
            name, np.arange(len(samples.q)), samples.q, cascade, samples.poses, threshold=estimator.policy.threshold
        )
        paths = _write_outputs(
            out_dir,
            lambda folder: {
                "samples": write_parquet(folder / "samples.parquet", result),
                "figure": error_figure(folder / "errors.png", result),
                "summary": write_summary(folder / "summary.json", report),
            },
        )
        for label, written in paths.items():
            console.print(f"{label:>10}: {written}")
    if as_json:
        click.echo(json.dumps(report, indent=2, sort_keys=True))
    else:
        _print_report(name, report, f"model {estimator.network.version}")


def _print_report(name: str, report: dict, title: str) -> None:
    """The evaluation report in the table `training evaluate` prints too."""
    table = Table(*REPORT_COLUMNS, title=title)
    for row in report_rows(escape(name), report):
        table.add_row(*row)
    wide_console().print(table)


@main.command("paper-experiment")
@model_option
@click.option("--dataset", help="Dataset id whose validation split is the second test set [none].")
@store_option
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=lambda: replays_dir() / "paper",
    show_default="$CABLESQUAD_HOME/replays/paper",
    help="Output folder for the report and figures.",
)
@click.option("--seed", default=0, show_default=True, help="Seed of the random starts of the baseline.")
@robot_option
@registry_option
@json_option
@reported
def paper_experiment_command(model, dataset, store_dir, out_dir, seed, robot_path, registry_dir, as_json) -> None:
    """The published evaluation with our code: 50-point trajectory (all of it, then its points inside and
    outside the wrench-closure workspace apart; and a validation split), random-start Newton-Raphson vs
    network alone vs cascade, next to the paper's table 4."""
    estimator = _estimator(robot_path, registry_dir, model, dict.fromkeys(ACCEPTANCE))
    validation = split_for_robot(Store(store_dir), dataset, "validation", estimator.network.robot_hash) if dataset else None
    with console.status("running the published experiment"):
        paths = _write_outputs(out_dir, lambda folder: paper_experiment(folder, estimator, validation, seed=seed))
    for label, path in paths.items():
        console.print(f"{label:>10}: {path}")
    record = from_json(paths["results"].read_text())
    if as_json:
        print_json(record | {"paths": {label: str(path) for label, path in paths.items()}})
        return
    for name, table in record["results"].items():
        printed = Table(*TABLE_4_COLUMNS, title=escape(name))
        for row in table_4_rows(table):
            printed.add_row(*row)
        wide_console().print(printed)
    click.echo(paths["report"])


def _writable_out(out_dir: Path) -> Path:
    """`out_dir`, refused before the replay when its folder cannot be written (read-only, or full)."""
    require_writable(out_dir.resolve().parent)
    return out_dir


def _write_outputs(out_dir: Path, write) -> dict[str, Path]:
    """Write into a hidden sibling folder and swap it into place, so a folder that exists is complete; a full disk or
    a read-only folder is one line naming `out_dir`, with the staging removed and what was there before kept."""
    out_dir = out_dir.resolve()
    with writing_to(out_dir), staged_folder(out_dir.parent) as staging:
        written = write(staging)
        replace_folder(staging, out_dir)
    return {label: out_dir / path.name for label, path in written.items()}


def _view(recording: Path, spawn: bool, serve: bool) -> None:
    if not (spawn or serve):
        return
    url = open_viewer(recording, spawn=spawn, serve=serve)
    if serve:
        console.print(f"web viewer: {url}  (Ctrl-C to stop)")
        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            pass


def _print_summary(report: dict, title: str) -> None:
    table = Table(
        "estimator", "converged", *(f"{a} mean +- std ({UNITS[a]})" for a in AXES), *(f"{a} max" for a in AXES), title=title
    )
    rows = [("network", report.get("network"), None), ("cascade", report.get("cascade"), report["cascade_convergence"])]
    if "baseline" in report:
        rows.append(("random-start NR", report["baseline"], report["baseline_convergence"]))
    for name, errors, rate in rows:
        converged = "-" if rate is None else f"{rate:.2%}"
        if errors is None:
            table.add_row(name, converged, *["-"] * 6)
            continue
        table.add_row(
            name,
            converged,
            *(f"{errors[a]['error_mean']:+.3g} +- {errors[a]['error_std']:.3g}" for a in AXES),
            *(f"{errors[a]['error_max']:.3g}" for a in AXES),
        )
    out = wide_console()
    if report["has_reference"]:
        out.print(table)
    else:
        out.print(
            f"[bold]{title}[/bold]\nno reference pose in this log: estimates, residuals and verdicts only; "
            f"cascade converged on {report['cascade_convergence']:.2%}"
        )
    latency = report["latency_us"]
    timed = f"p50 {latency['p50']:.0f} us, p99 {latency['p99']:.0f} us"
    if report["solve"] == "batch":
        timed = f"{latency['p50']:.0f} us, a batch's share"
    out.print(
        f"cascade solve time per sample: {timed}; verdicts: {', '.join(f'{k} {v}' for k, v in report['verdicts'].items() if v)}"
    )
    suspects = ", ".join(f"cable {cable}: {count}" for cable, count in report["suspect_cables"].items() if count)
    out.print(f"suspect cables (failed samples whose one inconsistent reading was named): {suspects or 'none'}")
