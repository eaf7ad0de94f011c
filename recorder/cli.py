"""`recorder`: simulate the robot side, record field runs to MCAP, inspect and recover logs."""

from __future__ import annotations

import ipaddress
import json
import time
from dataclasses import asdict, fields
from pathlib import Path

import click
from rich.markup import escape
from rich.table import Table

from cablesquad import paths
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
from cablesquad.version import software_version
from kinematics.robot import Robot
from recorder.calibration import Calibration
from recorder.disk_guard import DEFAULT_MIN_FREE_MB, MB, DiskGuard
from recorder.info import describe, log_files, state
from recorder.ingest import Ingest
from recorder.live_process import LiveProcess
from recorder.log_format import FORMAT_VERSION, LIVE_TOPIC_SCHEMAS, STATIC_TOPIC_SCHEMAS, TOPIC_SCHEMAS
from recorder.mcap_log import LogSeries, SplitPolicy, run_metadata
from recorder.record import TCP_IDLE_TIMEOUT_S, UDP_BUFFER_BYTES, Listen, Recorder, default_stem, write_ready_file
from recorder.salvage import Salvage, salvage, write_salvage
from recorder.simulate import CLEAN, DEFAULT_RATES, TRAJECTORIES, Imperfections, make_truth, schedule, send
from recorder.view_feed import TARGETS, ViewFeed
from recorder.wire import Kind, check_key

console = wide_console(stderr=True)
ESTIMATE_RATE_HZ = 20.0  # the tracker's default rate: one live estimate per reference pose


def _imperfection_options(command):
    """One option per field of `Imperfections`, e.g. --noise-ticks, defaulting to its value."""
    for spec in reversed(fields(Imperfections)):
        command = click.option(
            f"--{spec.name.replace('_', '-')}",
            spec.name,
            type=type(spec.default),
            help=f"{spec.metadata['help'].capitalize()} [{spec.default}].",
        )(command)
    return command


def _key(path: Path | None) -> bytes | None:
    """The shared key from a file of hex text (`openssl rand -hex 32`), refused when unreadable or short."""
    if path is None:
        return None
    try:
        return check_key(bytes.fromhex(path.read_text().strip()))
    except OSError as exc:
        raise click.ClickException(f"cannot read the key file {path}: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise click.ClickException(
            f"{path}: not a usable key ({exc}); expected hex text, e.g. from `openssl rand -hex 32`"
        ) from None


robot_option = robot_file_option("robot_yaml")
key_option = click.option(
    "--auth-key-file",
    "key_file",
    type=click.Path(dir_okay=False, path_type=Path),
    help="File with the shared key (hex, at least 16 bytes): frames carry a MAC (HMAC-SHA256) "
    "and frames without a valid one are refused and counted.",
)


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise click.BadParameter(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


@click.group(context_settings=CONTEXT_SETTINGS)
def main() -> None:
    """Encoder streams from the robot into crash-safe MCAP logs, and the log reader other packages use."""


@main.command()
@click.option("--to", "target", default="127.0.0.1:7400", show_default=True, help="HOST:PORT of the recorder.")
@click.option("--transport", type=click.Choice(["udp", "tcp"]), default="udp", show_default=True)
@click.option(
    "--trajectory",
    type=click.Choice(TRAJECTORIES),
    default="line",
    show_default=True,
    help="line: the published one; zigzag: across it between the cables; walk: random, anchors climbing.",
)
@click.option("--duration", default=10.0, show_default=True, help="Seconds of run.")
@click.option("--speed", default=1.0, show_default=True, help="Times real time; 0 sends as fast as possible.")
@robot_option
@click.option("--encoder-rate", default=DEFAULT_RATES[Kind.ANCHOR], show_default=True, help="Hz per anchor base.")
@click.option("--inclinometer-rate", default=DEFAULT_RATES[Kind.INCLINOMETER], show_default=True, help="Hz per inclinometer.")
@click.option(
    "--tracker-rate", default=DEFAULT_RATES[Kind.TRACKER], show_default=True, help="Hz of the reference tracker; 0: no tracker."
)
@click.option("--clean", is_flag=True, help="No imperfections at all (each can also be set below).")
@_imperfection_options
@click.option("--seed", default=0, show_default=True)
@click.option("--truth", type=click.Path(path_type=Path), help="Write the true poses and configurations (.npz).")
@key_option
@json_option
@reported
def simulate(
    target,
    transport,
    trajectory,
    duration,
    speed,
    robot_yaml,
    encoder_rate,
    inclinometer_rate,
    tracker_rate,
    clean,
    seed,
    truth,
    key_file,
    as_json,
    **overrides,
) -> None:
    """Play the robot side of a field run: every source's frames, with imperfections, sent to a recorder."""
    robot = Robot.from_yaml(robot_yaml)
    chosen = {k: v for k, v in overrides.items() if v is not None}
    imperfections = Imperfections(**{**(vars(CLEAN) if clean else {}), **chosen})
    rates = {Kind.ANCHOR: encoder_rate, Kind.INCLINOMETER: inclinometer_rate, Kind.TRACKER: tracker_rate}
    motion = make_truth(robot, trajectory, duration, seed)
    frames = schedule(robot, motion, imperfections, rates, seed, time.time_ns(), _key(key_file))
    if truth:
        motion.save(truth)
        console.print(f"truth written to {truth}")
    console.print(f"sending {len(frames)} frames ({trajectory}, {duration:g} s) to {transport}://{target}")
    try:
        sent = send(frames, _address(target), transport, speed)
    except OSError as exc:
        raise click.ClickException(f"cannot send to {transport}://{target}: {exc.strerror or exc}") from None
    console.print(f"sent {sent} frames")
    if as_json:
        print_json({"sent": sent, "frames": len(frames), "target": f"{transport}://{target}", "truth": truth and str(truth)})


@main.command()
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=paths.logs_dir,
    show_default="$CABLESQUAD_HOME/logs",
    help="Folder for the logs.",
)
@robot_option
@click.option("--bind", default="127.0.0.1", show_default=True, help="Interface to listen on (another one only when asked).")
@click.option(
    "--udp-port",
    type=click.IntRange(-1, 65535),
    default=7400,
    show_default=True,
    help="UDP port; -1 disables, 0 picks a free one.",
)
@click.option(
    "--tcp-port",
    type=click.IntRange(-1, 65535),
    default=-1,
    show_default=True,
    help="TCP port; -1 disables, 0 picks a free one.",
)
@click.option(
    "--allow",
    multiple=True,
    metavar="HOST",
    help="A robot's IPv4 address (repeatable): frames and TCP connections from any other are refused and counted"
    " (not_allowed). Default: every sender.",
)
@click.option(
    "--tcp-idle-timeout",
    type=click.FloatRange(min=0, min_open=True),
    default=TCP_IDLE_TIMEOUT_S,
    show_default=True,
    help="Close a TCP connection after this many seconds without a valid frame.",
)
@click.option("--bridge", default="", help="Bridge id, kept in the log's metadata.")
@click.option("--cables", default="", help="Stay cable ids, e.g. 'C12,C13'.")
@click.option("--note", default="", help="Operator note.")
@click.option("--duration", type=float, help="Stop after this many seconds (default: until Ctrl-C or SIGTERM).")
@click.option("--split-size-mb", type=float, default=0, show_default=True, help="Start a new file past this size (0: never).")
@click.option(
    "--split-duration", type=float, default=0, show_default=True, help="Start a new file past this many seconds (0: never)."
)
@click.option(
    "--min-free-mb",
    type=click.FloatRange(min=0),
    default=DEFAULT_MIN_FREE_MB,
    show_default=True,
    help="Free space to keep on the log folder's disk: refuse to start below it; while recording, checked every second,"
    " stop below it with the log closed properly (exit 1), and never start a --split-* file that would take the disk"
    " below it. The default keeps room for the system and other tools on a field laptop's shared disk (a full disk"
    " breaks more than the log) and is about 11 minutes at the rated 8,800 frames/s (0.75 MB/s). 0: no guard.",
)
@click.option(
    "--estimate",
    is_flag=True,
    help="Run the cascaded estimator on the live streams (a process of its own; ingest never waits for it) and write"
    " /squad/estimated_pose (CONVERGED samples) and /squad/estimator_status (every sample) into the log.",
)
@click.option("--model", default="champion", show_default=True, help="With --estimate: model version, unique prefix or alias.")
@home_folder_option("--registry", "registry_dir", paths.models_dir, "With --estimate: the model registry folder.")
@click.option(
    "--estimate-rate",
    type=click.FloatRange(min=0, min_open=True, max=1000),
    default=ESTIMATE_RATE_HZ,
    show_default=True,
    help="With --estimate: estimates a second, each on the newest complete set of readings (the tracker's default rate).",
)
@click.option(
    "--view",
    "view_target",
    metavar="spawn|serve|FILE.rrd",
    callback=lambda ctx, param, value: _view_target(value),
    help="A live Rerun view of the squad (the replay's scene, with --estimate its platform, residual and verdict) and"
    " each source's health: `spawn` the viewer, `serve` a web viewer on 127.0.0.1, or write FILE.rrd. Fed from a"
    " process of its own; a view that cannot open or stops is a warning, and the recording goes on.",
)
@click.option("--status/--no-status", default=True, show_default=True, help="Live status line on the terminal.")
@click.option(
    "--ready-file",
    type=click.Path(dir_okay=False, path_type=Path),
    help="Once listening, write the bound ports and the log path here as JSON (docs/log-format.md).",
)
@key_option
@json_option
@reported
def record(
    out,
    robot_yaml,
    bind,
    udp_port,
    tcp_port,
    allow,
    tcp_idle_timeout,
    bridge,
    cables,
    note,
    duration,
    split_size_mb,
    split_duration,
    min_free_mb,
    estimate,
    model,
    registry_dir,
    estimate_rate,
    view_target,
    status,
    ready_file,
    key_file,
    as_json,
) -> None:
    """Record a field run: listen for frames, write MCAP (flushed every second) until stopped."""
    robot = Robot.from_yaml(robot_yaml)
    key = _key(key_file)
    start = time.time()
    run = run_metadata(
        robot_name=robot.config.name,
        robot_config_hash=robot.content_hash,
        calibration=asdict(robot.config.encoders),
        bridge_id=bridge,
        cable_ids=cables,
        operator_note=note,
        software_version=software_version(),
        log_format=FORMAT_VERSION,
        start_time=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(start)),
        start_time_ns=str(time.time_ns()),
    )
    ports = None if udp_port < 0 else udp_port, None if tcp_port < 0 else tcp_port
    listen = Listen(bind, *ports, allow=_allowed(allow), tcp_idle_timeout_s=tcp_idle_timeout)
    ingest = Ingest(Calibration(robot.config), key, warn=lambda line: click.echo(f"warning: {line}", err=True))
    guard = DiskGuard(out, int(min_free_mb * MB)) if min_free_mb else None
    if guard:
        guard.refuse_start()
    live = _live_estimator(Path(robot_yaml), registry_dir, model, estimate_rate) if estimate else None
    view = _live_view(view_target, Path(robot_yaml), estimate) if view_target else None
    topics = TOPIC_SCHEMAS | STATIC_TOPIC_SCHEMAS | (LIVE_TOPIC_SCHEMAS if live else {})
    try:
        policy = SplitPolicy(int(split_size_mb * 1e6), split_duration)
        refuse_file = guard.refuse_file if guard else None
        series = LogSeries(out, default_stem(start), Path(robot_yaml).read_bytes(), run, policy, refuse_file, topics)
        # bound before the first file exists: a busy port leaves no log
        recorder = Recorder(listen, ingest, series, guard, live, view)
        series.writer(time.time_ns())
    except OSError as exc:
        raise click.ClickException(f"cannot write logs to {out}: {exc.strerror or exc}") from None
    for address in recorder.addresses:
        click.echo(f"listening on {address}" + (" (authenticated frames only)" if key else ""), err=True)
    if recorder.udp_buffer_bytes and recorder.udp_buffer_bytes < UDP_BUFFER_BYTES:
        click.echo(
            f"warning: the kernel granted a {recorder.udp_buffer_bytes / 2**20:.1f} MiB UDP receive buffer of the"
            f" {UDP_BUFFER_BYTES / 2**20:.0f} MiB asked; a pause of the recorder may lose datagrams at a squad's rate"
            f" (raise it with `sysctl -w net.core.rmem_max={UDP_BUFFER_BYTES}`, or run as root)",
            err=True,
        )
    if live:
        click.echo(f"estimating live with model {live.version} at {estimate_rate:g} Hz", err=True)
    click.echo(f"writing {out / default_stem(start)}_0.mcap", err=True)
    shown = status and console.is_terminal
    recorder.run(
        duration, _status_line if shown else None, None if ready_file is None else lambda: _write_ready(ready_file, recorder)
    )
    if shown:
        console.print()
    if live:
        click.echo(f"estimated live: {live.samples} samples, {live.converged} converged", err=True)
    if view:
        click.echo(f"live view: {view.sent} updates sent, {view.dropped} dropped (view updates only)", err=True)
    summary = recorder.ingest.summary()
    for name, counts in summary["sources"].items():
        click.echo(f"{name}: " + ", ".join(f"{k} {v}" for k, v in counts.items()), err=True)
    click.echo(f"rejected: {summary['rejected'] or 'none'}", err=True)
    for name, senders in summary["conflicting_senders"].items():
        click.echo(
            f"warning: {name} came from {len(senders)} senders at once ({', '.join(senders)}); their frames are mixed"
            " in the log, each with its sender in /squad/raw",
            err=True,
        )
    written = {path: path.stat().st_size for path in series.paths}
    if as_json:
        files = [{"path": str(path), "bytes": size} for path, size in written.items()]
        estimated = {"samples": live.samples, "converged": live.converged, "model": live.version} if live else None
        viewed = {"target": view_target, "updates": view.sent, "dropped": view.dropped} if view else None
        ending = {"files": files, "failure": recorder.failure, "stopped": recorder.stopped, "estimated": estimated}
        print_json(summary | ending | {"view": viewed})
    else:
        for path, size in written.items():
            click.echo(f"wrote {path} ({size / 1e6:.2f} MB)")
    if recorder.failure:
        raise click.ClickException(f"stopped recording: {recorder.failure}")


def _live_estimator(robot_yaml: Path, registry: Path, model: str, rate_hz: float) -> LiveProcess:
    """The estimator process for `--estimate`, once it has loaded the model (a model it cannot find, or one for
    another robot, is refused here, before anything listens or is written)."""
    live = LiveProcess(robot_yaml, registry, model, rate_hz, lambda line: click.echo(f"warning: {line}", err=True))
    live.wait_ready()
    return live


def _view_target(value: str | None) -> str | None:
    """`--view`'s value: spawn, serve or a FILE.rrd; anything else is refused by name."""
    if value is None or value in TARGETS or value.endswith(".rrd"):
        return value
    raise click.BadParameter(f"{value!r}: expected spawn, serve or a FILE.rrd", param_hint="'--view'")


def _live_view(target: str, robot_yaml: Path, estimate: bool) -> ViewFeed | None:
    """The view process for `--view`, once it has opened its target; one that cannot (no viewer to spawn, a file it
    cannot create) is a warning, and the recording goes on without it."""
    warn = lambda line: click.echo(f"warning: {line}", err=True)
    view = ViewFeed(target, robot_yaml, estimate, warn)
    try:
        click.echo(view.wait_ready(), err=True)
    except UserError as exc:
        warn(f"{exc}; recording without the live view")
        return None
    return view


def _allowed(hosts: tuple[str, ...]) -> frozenset[str]:
    """The `--allow` addresses as the recorder compares them (IPv4, canonical form); refused by value when not one."""
    try:
        return frozenset(str(ipaddress.IPv4Address(host)) for host in hosts)
    except ValueError as exc:
        raise click.BadParameter(f"{exc}; expected a robot's IPv4 address, e.g. 192.168.1.31", param_hint="'--allow'") from None


def _write_ready(path: Path, recorder: Recorder) -> None:
    """The ready file; when it cannot be written, the run is refused (`Recorder.run` closes the still empty log)."""
    try:
        write_ready_file(path, recorder)
    except OSError as exc:
        raise click.ClickException(f"cannot write the ready file {path}: {exc.strerror or exc}") from None


def _status_line(recorder: Recorder) -> None:
    stats = recorder.ingest.stats.values()
    rate = sum(s.received_this_second for s in stats)
    lost = sum(s.lost for s in stats)
    size = sum(p.stat().st_size for p in recorder.series.paths) / 1e6
    minutes = recorder.guard.minutes_left() if recorder.guard else None
    left = "" if minutes is None else f"  disk: {minutes:.0f} min left" if minutes < 6000 else "  disk: > 100 h left"
    live = recorder.live
    left += f"  poses {live.converged}/{live.samples} converged" if live else ""
    left += f"  view updates dropped {recorder.view.dropped}" if recorder.view and recorder.view.dropped else ""
    console.print(
        f"\r{rate:6d} frames/s  lost {lost}  rejected {sum(recorder.ingest.rejected.values())}  {size:.1f} MB{left}", end=""
    )


@main.command()
@click.argument("logs", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the description as JSON (a list when several logs are given).")
@reported
def info(logs: tuple[Path, ...], as_json: bool) -> None:
    """Topics, counts, duration, rates, loss and metadata of each LOG (a folder: its *.mcap in name order); an
    unreadable log is one line, the others are still described, and the exit status is then 1."""
    files = log_files(logs)
    described, failed = [], 0
    for log in files:
        try:
            described.append(describe(log))
        except UserError as exc:
            failed += 1
            click.echo(f"Error: {exc}", err=True)
            continue
        if not as_json:
            _print_info(log, described[-1])
    if as_json and (described or len(files) > 1):
        shown = described[0] if len(files) == 1 else described
        click.echo(json.dumps(shown, indent=2, sort_keys=True))
    if failed:
        raise click.exceptions.Exit(1)


def _print_info(log: Path, described: dict) -> None:
    """One log's description as a crew reads it: its state, a row per topic and per source, run metadata, counters."""
    out = wide_console()
    hint = "" if described["intact"] else " (`recorder recover` writes what is intact as a valid MCAP)"
    out.print(f"[bold]{escape(str(log))}[/bold]: {described['duration_s']} s, {escape(described['state'])}{hint}")
    table = Table("topic", "type", "messages", "rate Hz")
    for topic, t in sorted(described["topics"].items()):
        table.add_row(escape(topic), escape(t["type"]), str(t["messages"]), str(t["rate_hz"] or "-"))
        for source, s in t["sources"].items():
            table.add_row(f"  {escape(source)}", "", str(s["messages"]), str(s["rate_hz"] or "-"))
    out.print(table)
    for key, value in described["run"].items():
        out.print(f"  {key}: {value}")
    summary = described["end"].get("summary")
    if isinstance(summary, dict):
        for name, counts in summary.get("sources", {}).items():
            out.print(f"  {name}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        out.print(f"  rejected: {summary.get('rejected') or 'none'}")


@main.command()
@click.argument("log", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    help="File or folder to write to, e.g. on another disk (default: LOG with .recovered.mcap).",
)
@json_option
@reported
def recover(log: Path, out: Path | None, as_json: bool) -> None:
    """Salvage a damaged or truncated log into a valid indexed MCAP, keeping every intact message."""
    out = out / log.with_suffix(".recovered.mcap").name if out and out.is_dir() else out or log.with_suffix(".recovered.mcap")
    if out.exists():
        raise click.ClickException(f"{out} exists; choose another --out")
    found = salvage(log)
    if not (found.schemas or found.metadata or found.attachments):
        raise click.ClickException(f"{log}: nothing to recover (no intact record after its header)")
    try:
        written = write_salvage(found, out)
    except OSError as exc:
        raise click.ClickException(f"cannot write {out}: {exc.strerror or exc}; nothing was written") from None
    click.echo(f"{log}: {state(found)}; {written} messages kept, {_lost(found)}", err=True)
    if as_json:
        lost = _lost_count(found)
        print_json(
            {"log": str(log), "state": state(found), "kept": written, "lost": lost, "complete": found.complete, "path": str(out)}
        )
    else:
        click.echo(f"wrote {out}")


def _lost_count(found: Salvage) -> int | None:
    """How many messages `recover` could not keep (None: unknown); those after the cut of a log not closed are not in
    the file to count."""
    if not (found.lost_chunks or found.orphans):
        return 0
    return None if found.lost_messages is None else found.lost_messages + found.orphans


def _lost(found: Salvage) -> str:
    """`_lost_count` in words."""
    lost = _lost_count(found)
    known = "an unknown number" if lost is None else f"{lost}"
    counted = "none" if not (found.lost_chunks or found.orphans) else known
    return f"{counted} lost" + ("" if found.complete else " before the cut (what was written after it is not in the file)")
