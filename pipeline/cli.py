"""`pipeline`: build versioned datasets from recipes, field logs and paper text; inspect them."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import click
import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cablesquad import paths
from cablesquad.atomic import write_file
from cablesquad.cli import CONTEXT_SETTINGS, ConfigFile, home_folder_option, json_option, print_json, reported, wide_console
from cablesquad.splits import SPLITS
from kinematics.robot import Robot
from pipeline.calibrate import GROUPS, check_priors
from pipeline.calibrate import calibrate as fit_geometry
from pipeline.calibrate import robot_yaml as calibrated_yaml
from pipeline.calibration_report import as_json as report_json
from pipeline.calibration_report import parameter_table, provenance, undetermined_lines, verdict_lines
from pipeline.recipe import load_recipe
from pipeline.sources import field_samples, paper_text_samples
from pipeline.store import BuildOptions, Store, diff
from recorder.reader import BACKWARDS_TOLERANCE_NS
from recorder.windows import REPEATED

console = wide_console(stderr=True)
store_option = home_folder_option("--store", "store_dir", paths.datasets_dir, "Dataset store folder.")


def _logs(paths: tuple[Path, ...]) -> tuple[Path, ...]:
    """Files as given, folders as the .mcap files inside them (sorted)."""
    out = []
    for path in paths:
        if path.is_dir():
            found = sorted(path.glob("*.mcap"))
            if not found:
                console.print(f"warning: {path} holds no *.mcap logs", markup=False, highlight=False)
            out += found
        elif path.is_file():
            out.append(path)
        else:
            raise click.ClickException(f"{path}: no such log file or folder")
    return tuple(out)


def _in_folders(paths: tuple[Path, ...]) -> frozenset[Path]:
    """The logs `_logs` found in the folders among `paths`: a batch, where one that cannot be used is skipped."""
    return frozenset(log for path in paths if path.is_dir() for log in path.glob("*.mcap"))


def _warn(text: str) -> None:
    """One warning line on stderr, never wrapped, `text` shown as it is (no markup)."""
    console.print(f"[yellow]warning[/yellow]: {escape(text)}", soft_wrap=True)


@click.group(context_settings=CONTEXT_SETTINGS)
def main() -> None:
    """Versioned datasets from field logs and inverse-kinematics simulation, and geometry calibration."""


@main.command("build-dataset")
@click.argument("recipe", type=ConfigFile("dataset"), default="paper")
@click.option(
    "--log", "logs", multiple=True, type=click.Path(path_type=Path), help="Field log (.mcap) or folder of logs; repeatable."
)
@click.option(
    "--paper-txt",
    "papers",
    multiple=True,
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="13-column paper text file (cm, degrees); repeatable.",
)
@click.option("--no-synthetic", is_flag=True, help="Only field and paper samples, none simulated from the recipe.")
@click.option("--max-field", default=0, show_default=True, help="At most this many field samples (seeded draw; 0: all).")
@click.option("--field-weight", default=1.0, show_default=True, help="Training weight of each field sample (finite, > 0).")
@click.option("--max-gap", default=0.25, show_default=True, help="Longest gap (s) a field sample may be interpolated across.")
@click.option(
    "--strict",
    is_flag=True,
    help="Refuse damaged logs instead of reading what is intact, and a log of a --log folder that cannot be used instead of skipping it.",
)
@click.option(
    "--recalibrate",
    is_flag=True,
    help="Convert logs recorded with another robot file using the recipe robot's calibration (else refused).",
)
@click.option("--workers", type=int, help="Processes for synthetic generation [all cores].")
@store_option
@json_option
@reported
def build_dataset(
    recipe, logs, papers, no_synthetic, max_field, field_weight, max_gap, strict, recalibrate, workers, store_dir, as_json
) -> None:
    """Build an immutable dataset version from RECIPE (a file or a packaged name; default: paper,
    the published data set), field logs and paper text files, and print its id."""
    if not (math.isfinite(field_weight) and field_weight > 0):
        raise click.ClickException(f"--field-weight must be a finite number above 0, got {field_weight}")
    parsed = load_recipe(recipe)
    store = Store(store_dir)
    options = BuildOptions(
        logs=_logs(logs),
        found_logs=_in_folders(logs),
        paper_files=papers,
        synthetic=not no_synthetic,
        max_field=max_field,
        field_weight=field_weight,
        max_gap_s=max_gap,
        strict=strict,
        recalibrate=recalibrate,
        workers=workers,
    )
    started = time.perf_counter()
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=True, disable=not console.is_terminal) as progress:
        task = progress.add_task(f"building {parsed.name}", total=None)
        manifest, new = store.build(parsed, options, lambda n: progress.advance(task, n))
    skipped = [entry for entry in manifest["inputs"] if entry.get("skipped")]
    for entry in manifest["inputs"]:
        if entry.get("skipped"):
            _warn(f"skipped {entry['path']}: {entry['skipped']}")
        elif entry.get("damaged"):
            _warn(f"{entry['damaged']}; its intact part was used")
        if entry.get("backwards"):
            console.print(
                f"[yellow]warning[/yellow]: {entry['path']}: time goes backwards; {entry['backwards']} measurements "
                f"stamped more than {BACKWARDS_TOLERANCE_NS / 1e9:g} s before ones already logged were left out"
            )
        if entry.get("repeated"):
            _warn(f"{entry['path']}: {entry['repeated']} {REPEATED}")
    if skipped:
        _warn(f"{len(skipped)} of {len(options.logs)} logs skipped; the manifest's inputs list them with the reason")
    for note in manifest.get("notes", []):
        console.print(f"[bold]note[/bold]: {escape(note)}")
    _print_counts(manifest, console)
    state = "built" if new else "already in the store (same inputs, same id)"
    folder = store.resolve(manifest["id"])
    console.print(f"{state} in {time.perf_counter() - started:.1f} s: {folder}")
    if as_json:
        print_json(manifest | {"path": str(folder), "new": new})
    else:
        click.echo(manifest["id"])


def _print_counts(manifest: dict, out: Console) -> None:
    table = Table("source", *SPLITS, "total", title=f"dataset {manifest['id'][:12]} ({manifest['recipe']['name']})")
    for source, counts in sorted(manifest["counts"].items()):
        table.add_row(source, *(f"{counts.get(s, 0):,}" for s in SPLITS), f"{sum(counts.values()):,}")
    out.print(table)


@main.command("list")
@store_option
@json_option
@reported
def list_versions(store_dir, as_json) -> None:
    """The dataset versions in the store."""
    problems: list[str] = []
    versions = Store(store_dir).versions(problems)
    for problem in problems:
        console.print(f"[yellow]warning[/yellow]: left out {problem}")
    if as_json:
        print_json([_listing(m) for m in versions])
        return
    if not versions:
        console.print(f"no datasets in {store_dir}")
        return
    table = Table("id", "recipe", "rows", "sources", "inputs")
    for m in map(_listing, versions):
        table.add_row(m["id"][:16], m["recipe"], f"{m['rows']:,}", ", ".join(m["sources"]), str(m["inputs"]))
    wide_console().print(table)


def _listing(manifest: dict) -> dict:
    """A version's row of `pipeline list`: id, recipe name, rows, sources (sorted) and the number of inputs."""
    return {
        "id": manifest["id"],
        "recipe": manifest["recipe"]["name"],
        "rows": manifest["rows"],
        "sources": sorted(manifest["counts"]),
        "inputs": len(manifest["inputs"]),
    }


@main.command()
@click.argument("dataset_id")
@click.option("--json", "as_json", is_flag=True, help="The whole manifest as JSON.")
@store_option
@reported
def show(dataset_id, as_json, store_dir) -> None:
    """Manifest, counts and per-column statistics of a version (an id or a unique prefix)."""
    manifest = Store(store_dir).manifest(dataset_id)
    if as_json:
        click.echo(json.dumps(manifest, indent=2, sort_keys=True))
        return
    out = wide_console()
    out.print(
        f"[bold]{manifest['id']}[/bold]  recipe {manifest['recipe']['name']} ({manifest['recipe']['hash'][:12]}), "
        f"robot {manifest['robot']['name']} ({manifest['robot']['hash'][:12]}), seed {manifest['seed']}, "
        f"code {manifest['code_version']}"
    )
    _print_counts(manifest, out)
    stats = Table("column", "mean", "std", "min", "max")
    for name, s in manifest["statistics"].items():
        stats.add_row(name, *(f"{s[k]:.6g}" if s.get(k) is not None else "-" for k in ("mean", "std", "min", "max")))
    out.print(stats)
    for entry in manifest["inputs"]:
        out.print(
            f"input {entry['kind']} {entry['path']} sha256 {entry['sha256'][:12]} "
            + (f"skipped: {entry['skipped']}" if entry.get("skipped") else f"{entry.get('samples', 0)} samples")
        )


@main.command("diff")
@click.argument("first")
@click.argument("second")
@store_option
@click.option("--json", "as_json", is_flag=True, help="Accepted as by every command: the diff is printed as JSON either way.")
@reported
def diff_versions(first, second, store_dir, as_json) -> None:
    """What changed from version FIRST to SECOND: inputs, recipe, counts, statistics."""
    store = Store(store_dir)
    print_json(diff(store.manifest(first), store.manifest(second)))


@main.command()
@click.argument("dataset_id")
@click.option("--format", "fmt", type=click.Choice(["paper-txt", "csv", "parquet"]), default="paper-txt", show_default=True)
@click.option("--split", type=click.Choice(SPLITS), help="Only this split.")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="File to write.")
@store_option
@json_option
@reported
def export(dataset_id, fmt, split, out, store_dir, as_json) -> None:
    """Write a version as the paper's 13-column text (cm, degrees), CSV or one Parquet file."""
    written = Store(store_dir).export(dataset_id, fmt, out, split)
    console.print(f"wrote {written:,} rows to {out}")
    if as_json:
        print_json({"path": str(out), "rows": written, "format": fmt, "split": split})


@main.command()
@click.argument("robot_yaml", type=ConfigFile("robot"))
@click.option(
    "--log", "logs", multiple=True, type=click.Path(path_type=Path), help="Log with reference poses, or a folder; repeatable."
)
@click.option(
    "--paper-txt",
    "papers",
    multiple=True,
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="13-column paper text file with reference poses; repeatable. Its noise is the digits it was printed to.",
)
@click.option("--max-gap", default=0.25, show_default=True, help="Longest gap (s) a log sample may be interpolated across.")
@click.option(
    "--fit",
    "groups",
    default=",".join(GROUPS),
    show_default=True,
    help="Parameter groups to fit (comma-separated); the others are held at the drawing.",
)
@click.option(
    "--prior",
    "priors",
    multiple=True,
    metavar="GROUP=STD",
    help="A group's tolerance around the drawing (one std): m for base, attachments and offsets, a fraction for "
    "scales, deg for inclinometers; default base=1 attachments=0.1 offsets=0.005 scales=0.01 inclinometers=1. Repeatable.",
)
@click.option("--reference-noise-mm", default=0.5, show_default=True, help="Std of a log's reference positions (tracker).")
@click.option("--reference-noise-deg", default=0.03, show_default=True, help="Std of a log's reference angles (tracker).")
@click.option("--force", is_flag=True, help="Write the robot file even when the fit is refused (marked NOT ACCEPTED in it).")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Calibrated robot file to write.")
@json_option
@reported
def calibrate(
    robot_yaml, logs, papers, max_gap, groups, priors, reference_noise_mm, reference_noise_deg, force, out, as_json
) -> None:
    """Fit the geometry and encoder constants of ROBOT_YAML (a file or a packaged name) to samples with
    reference poses: a MAP fit around the drawing's tolerances (base points 1 m, attachments 10 cm, length
    offsets 5 mm, encoder scales 1%, inclinometers 1 deg). The robot file is written only when the residual
    is consistent with the samples' noise (exit 1 otherwise, unless --force)."""
    if out.exists():
        raise click.ClickException(f"{out} exists; choose another --out")
    chosen = tuple(g.strip() for g in groups.split(",") if g.strip())
    tolerances = _priors(priors)
    robot = Robot.from_yaml(robot_yaml)
    samples = [field_samples(p, robot, max_gap, strict=False) for p in _logs(logs)] + [paper_text_samples(p) for p in papers]
    usable = [s for s in samples if len(s.poses)]
    if not usable:
        raise click.ClickException("no samples with reference poses: give --log runs with a tracker or --paper-txt files")
    log_std = _log_noise(robot, reference_noise_mm / 1e3, math.radians(reference_noise_deg))
    input_std = np.concatenate([_input_std(s, log_std) for s in usable])
    q, lengths, poses = (np.concatenate([getattr(s, k) for s in usable]) for k in ("q", "lengths", "poses"))
    result = fit_geometry(robot.config, q, lengths, poses, input_std, chosen, tolerances)
    console.print(parameter_table(result, f"calibration of {robot.config.name} on {len(poses):,} samples"))
    residuals = {label: _residual(r) for label, r in (("before", result.residual_before), ("after", result.residual_after))}
    for label, residual in residuals.items():
        console.print(f"residual {label}: RMS {residual['rms_m']:.3e} m, max {residual['max_m']:.3e} m per sample")
    for line in undetermined_lines(result):
        console.print(f"[yellow]{escape(line)}[/yellow]")
    for line in verdict_lines(result):
        console.print(escape(line))
    written = result.accepted or force
    if written:
        name = robot.config.name if robot.config.name.endswith("-calibrated") else f"{robot.config.name}-calibrated"
        calibrated = dataclasses.replace(result.robot, name=name)
        write_file(out, calibrated_yaml(calibrated, provenance(result, [s.lineage for s in usable])))
    if as_json:
        document = {"robot": robot.config.name, "samples": len(poses), **report_json(result), "residual": residuals}
        print_json(document | {"path": str(out) if written else None})
    elif written:
        click.echo(f"wrote {out}" + ("" if result.accepted else " (NOT ACCEPTED: written with --force)"))
    if not written:
        raise click.ClickException(
            f"calibration refused: nothing written to {out} (--force writes it anyway, marked as not accepted)"
        )


def _priors(options: tuple[str, ...]) -> dict[str, float]:
    """`--prior GROUP=STD` options as tolerances in the parameters' units (inclinometers: deg to rad)."""
    out = {}
    for option in options:
        group, _, value = option.partition("=")
        try:
            std = float(value)
        except ValueError:
            raise click.BadParameter(f"{option!r}: expected GROUP=STD, e.g. base=0.5", param_hint="--prior") from None
        out[group.strip()] = math.radians(std) if group.strip() == "inclinometers" else std
    return check_priors(out)


def _input_std(samples, log_std: np.ndarray) -> np.ndarray:
    """The standard deviation (N, 13) of each input of each sample: a text file's printed step (uniform
    rounding: step / sqrt(12)); a log's sensor noise, grown by how far its interpolated measurements may be off."""
    if samples.printed_step is not None:
        return np.tile(samples.printed_step / math.sqrt(12.0), (len(samples.poses), 1))
    std = np.tile(log_std, (len(samples.poses), 1))
    std[:, :10] = np.hypot(std[:, :10], samples.spread)
    return std


def _log_noise(robot: Robot, reference_m: float, reference_rad: float) -> np.ndarray:
    """The standard deviation of each of a log sample's 13 inputs: the robot file's noise model for the
    measurements, the tracker's for the reference pose."""
    noise = robot.noise
    return np.array(
        [noise.length_m] * 4 + [noise.anchor_m] * 4 + [noise.inclination_rad] * 2 + [reference_m] * 2 + [reference_rad]
    )


def _residual(residual: np.ndarray) -> dict[str, float]:
    """RMS and maximum of the per-sample residuals (m)."""
    return {"rms_m": float(np.sqrt(np.mean(residual**2))), "max_m": float(residual.max())}
