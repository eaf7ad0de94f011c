"""The fault matrix: every command that reads a file, against each class of faulty file (empty, truncated, a flipped
byte, random bytes, a valid file of another kind, huge, wrong types, out-of-range and non-finite numbers, wrong units,
duplicate keys, a folder or a dangling symlink where the file should be). Each case exits non-zero with one line that
names the file (or, where the docs promise reading a damaged log as far as intact, exits 0 with a warning that counts
what was lost), without a traceback, and leaves every file that was there byte-identical and nothing new behind.

The cases run in-process (a CLI start-up costs seconds of imports); `test_a_real_run_gives_the_same_line` runs one
case per command as a real subprocess. `CABLESQUAD_FAULT_MATRIX=FILE` writes the table of docs/reliability.md to FILE.
chmod 000 does not stop root from reading, so "cannot read" is a folder or a dangling symlink in the file's place."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from click.testing import CliRunner

from kinematics.cli import main as kinematics_main
from kinematics.robot import Robot
from pipeline.cli import main as pipeline_main
from pipeline.recipe import load_recipe
from pipeline.sources import to_paper_text
from pipeline.store import BuildOptions, Store
from recorder.cli import main as recorder_main
from replay.cli import main as replay_main
from testkit import quick_model
from tests.conftest import PAPER_YAML
from tests.pipeline.helpers import write_recipe
from tests.pipeline.test_sources_hostile import foreign_mcap
from tests.recorder.test_damaged_logs import write_log
from tests.test_hostile_configs import PAPER_U, alias_bomb, in_centimetres
from tests.training.helpers import add_quick_version, write_train_config
from training.cli import main as training_main

BIN = Path(sys.executable).parent
GUARD_S = 30.0  # a case must finish within this; the 5 s goal is measured and reported
MAINS = {"kinematics": kinematics_main, "pipeline": pipeline_main, "training": training_main, "replay": replay_main,
         "recorder": recorder_main}  # fmt: skip
SIZE_BOMB_BYTES = 256 << 20  # sparse: costs no disk
BIG_FILE_BYTES = 64 << 20  # files above this are compared by size, mtime and their first and last MiB
MILLION = 1_000_000
RESULTS: dict[tuple[str, str], list[tuple[bool, float]]] = {}


# The good files, made once per module: a case folder is a copy of them with one file damaged.


def paper_text(path: Path) -> Path:
    """20 samples of the nominal configuration as 13-column paper text."""
    q, poses = quick_model.nominal_samples(Robot.from_yaml(PAPER_YAML), 20, seed=5)
    np.savetxt(path, to_paper_text(q[:, 4:], q[:, :4], poses))
    return path


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """A folder of good inputs: robot, recipe, training config, paper text, a 5-chunk log, a store of one dataset,
    a registry of one model (the champion)."""
    root = tmp_path_factory.mktemp("fault-matrix-good")
    shutil.copy(PAPER_YAML, root / "robot.yaml")
    shutil.copy(write_recipe(root), root / "recipe.yaml")
    shutil.copy(write_train_config(root, trainer__max_epochs=1), root / "train.yaml")
    (root / "small.yaml").unlink()
    paper_text(root / "samples.txt")
    write_log(root / "log.mcap")
    Store(root / "store").build(load_recipe(root / "recipe.yaml"), BuildOptions(workers=1))
    version = add_quick_version(root / "models", 0)
    (root / "models" / "aliases.json").write_text(json.dumps({"champion": version}))
    (root / "models" / ".lock").touch()  # as in every registry a fit has written to
    other = add_quick_version(root / "other-models", 1)  # the weights of another model: a valid file of the same kind
    shutil.copy(root / "other-models" / other / "model.safetensors", root / "foreign.safetensors")
    shutil.rmtree(root / "other-models")
    foreign_mcap(root / "foreign.mcap")
    pq.write_table(pa.table({"a": [1, 2, 3]}), root / "foreign.parquet")
    return root


@dataclass(frozen=True)
class Case:
    """The paths of one case's copy of the good inputs."""

    root: Path

    @property
    def dataset(self) -> Path:
        return next(p for p in (self.root / "store").iterdir() if not p.name.startswith("."))

    @property
    def shard(self) -> Path:
        return next(self.dataset.glob("*.parquet"))

    @property
    def version(self) -> Path:
        return next(p for p in (self.root / "models").iterdir() if p.is_dir())


# Faults. Each takes the good bytes and the case, and returns the faulty bytes (or changes the file itself).


def truncated(fraction: float) -> Callable[[bytes, Case], bytes]:
    return lambda data, case: data[: int(len(data) * fraction)]


def flipped(data: bytes, case: Case) -> bytes:
    """The middle byte XOR 0x80: in text, never another valid character."""
    out = bytearray(data)
    out[len(data) // 2] ^= 0x80
    return bytes(out)


def random_bytes(data: bytes, case: Case) -> bytes:
    return np.random.default_rng(7).bytes(4096)


def folder(path: Path) -> None:
    path.unlink()
    path.mkdir()


def dangling(path: Path) -> None:
    path.unlink()
    path.symlink_to(path.parent / "gone")


def size_bomb(path: Path) -> None:
    """The good file followed by NUL bytes up to 256 MiB (a sparse file)."""
    os.truncate(path, SIZE_BOMB_BYTES)


@dataclass(frozen=True)
class Fault:
    """A fault class and a way to make it: bytes in, bytes out, or a change to the path itself."""

    kind: str
    change: Callable[[bytes, Case], bytes] | None = None
    path_change: Callable[[Path], None] | None = None

    def apply(self, path: Path, case: Case) -> None:
        if self.path_change:
            self.path_change(path)
        else:
            assert self.change is not None
            path.write_bytes(self.change(path.read_bytes(), case))


GENERIC = {
    "empty": Fault("empty", lambda data, case: b""),
    "truncated-10%": Fault("truncated", truncated(0.1)),
    "truncated-50%": Fault("truncated", truncated(0.5)),
    "truncated-90%": Fault("truncated", truncated(0.9)),
    "flipped-byte": Fault("flipped byte", flipped),
    "random-bytes": Fault("random bytes", random_bytes),
    "size-bomb-256MiB": Fault("huge", path_change=size_bomb),
    "a-folder": Fault("cannot read", path_change=folder),
    "dangling-symlink": Fault("cannot read", path_change=dangling),
}


def yaml_edit(edit: Callable[[dict], None]) -> Callable[[bytes, Case], bytes]:
    """A YAML file parsed, changed by `edit` and written back."""

    def change(data: bytes, case: Case) -> bytes:
        parsed = yaml.safe_load(data)
        edit(parsed)
        return yaml.safe_dump(parsed).encode()

    return change


def setting(dotted: str, value: object) -> Callable[[dict], None]:
    def edit(parsed: dict) -> None:
        *parents, last = dotted.split(".")
        for key in parents:
            parsed = parsed[key]
        parsed[last] = value

    return edit


def text(make: Callable[[], str]) -> Callable[[bytes, Case], bytes]:
    return lambda data, case: make().encode()


def appended(tail: str) -> Callable[[bytes, Case], bytes]:
    return lambda data, case: data + tail.encode()


def other_file(name: str) -> Callable[[bytes, Case], bytes]:
    """The bytes of another good input of the case (a valid file of another kind)."""
    return lambda data, case: (case.root / name).read_bytes()


ALIAS_LEVELS = ", ".join(["&l0 [1, 1, 1, 1, 1, 1, 1, 1, 1]"] + [f"&l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, 9)])
YAML_HUGE = {
    "alias-bomb": Fault("huge", appended(f"bomb: [{ALIAS_LEVELS}]\n")),
    "list-10^6": Fault("huge", appended(f"many: [{', '.join(['0'] * MILLION)}]\n")),
}
ROBOT = {
    "foreign-recipe": Fault("foreign format", other_file("recipe.yaml")),
    "alias-bomb": Fault("huge", text(alias_bomb)),
    "list-10^6": Fault(
        "huge", lambda data, case: data.replace(PAPER_U.encode(), f"  u_m: [{', '.join(['0.0'] * MILLION)}]".encode())
    ),
    "wrong-type": Fault("wrong types", yaml_edit(setting("nominal.u_m", "forty"))),
    "out-of-range": Fault("out of range", yaml_edit(setting("nominal.alpha_deg", 1e9))),
    "non-finite": Fault("non-finite", yaml_edit(setting("platform_mass_kg", float("nan")))),
    "centimetres": Fault("wrong units", text(in_centimetres)),
    "duplicate-key": Fault("duplicate keys", appended("\nname: other\n")),
}
RECIPE = {
    "foreign-robot": Fault("foreign format", other_file("robot.yaml")),
    **YAML_HUGE,
    "wrong-type": Fault("wrong types", yaml_edit(setting("configurations.count", "many"))),
    "out-of-range": Fault("out of range", yaml_edit(setting("configurations.count", 10**12))),
    "non-finite": Fault("non-finite", yaml_edit(setting("configurations.alpha_deg", [28.0, float("inf")]))),
    "offsets-in-cm": Fault("wrong units", yaml_edit(setting("configurations.u_offset_m", [-25.0, 25.0]))),
    "duplicate-key": Fault("duplicate keys", appended("seed: 1\n")),
}
TRAIN = {
    "foreign-robot": Fault("foreign format", other_file("robot.yaml")),
    **YAML_HUGE,
    "wrong-type": Fault("wrong types", yaml_edit(setting("optim.lr", "fast"))),
    "out-of-range": Fault("out of range", yaml_edit(setting("optim.batch_size", 10**12))),
    "non-finite": Fault("non-finite", yaml_edit(setting("optim.lr", float("nan")))),
    "duplicate-key": Fault("duplicate keys", appended("seed: 1\n")),
}


def paper_rows(edit: Callable[[list[list[str]]], None]) -> Callable[[bytes, Case], bytes]:
    """Paper text with its rows (lists of column strings) changed by `edit`."""

    def change(data: bytes, case: Case) -> bytes:
        rows = [line.split() for line in data.decode().splitlines()]
        edit(rows)
        return "\n".join(" ".join(row) for row in rows).encode() + b"\n"

    return change


def cell(row: int, column: int, value: str) -> Callable[[list[list[str]]], None]:
    def edit(rows: list[list[str]]) -> None:
        rows[row][column] = value

    return edit


def scaled(factor: float) -> Callable[[list[list[str]]], None]:
    def edit(rows: list[list[str]]) -> None:
        for row in rows:
            row[:8] = [repr(float(v) * factor) for v in row[:8]]  # the lengths and anchor travels

    return edit


PAPER = {
    "foreign-robot": Fault("foreign format", other_file("robot.yaml")),
    "row-of-10^6": Fault("huge", appended(" ".join(["1"] * MILLION) + "\n")),
    "wrong-type": Fault("wrong types", paper_rows(cell(3, 2, "forty"))),
    "out-of-range": Fault("out of range", paper_rows(cell(3, 0, "1e300"))),
    "non-finite": Fault("non-finite", paper_rows(cell(3, 1, "nan"))),
    "in-mm": Fault("wrong units", paper_rows(scaled(10.0))),
}


def json_edit(edit: Callable[[dict], None]) -> Callable[[bytes, Case], bytes]:
    """A JSON file parsed, changed by `edit` and written back (NaN allowed: a hand-edited or foreign file)."""

    def change(data: bytes, case: Case) -> bytes:
        parsed = json.loads(data)
        edit(parsed)
        return json.dumps(parsed).encode()

    return change


def duplicated(key: str, value: object) -> Callable[[bytes, Case], bytes]:
    """`key` given twice: the file's own value first, then `value` (a reader taking the last one reads `value`)."""
    return lambda data, case: data.rstrip().removesuffix(b"}") + f', "{key}": {json.dumps(value)}}}'.encode()


JSON_HUGE = {
    "deep-nesting": Fault("huge", text(lambda: "[" * 100_000 + "]" * 100_000)),
}
MANIFEST = {
    "foreign-card": Fault("foreign format", lambda data, case: (case.version / "card.json").read_bytes()),
    **JSON_HUGE,
    "list-10^6": Fault("huge", json_edit(setting("shards", [{"file": "x.parquet"}] * MILLION))),
    "wrong-type": Fault("wrong types", json_edit(setting("shards", "all"))),
    "out-of-range": Fault("out of range", json_edit(setting("rows", -5))),
    "non-finite": Fault("non-finite", json_edit(lambda m: next(iter(m["statistics"].values())).update(mean=float("nan")))),
    "duplicate-key": Fault("duplicate keys", duplicated("rows", 7)),
}
CARD = {
    "foreign-manifest": Fault("foreign format", lambda data, case: (case.dataset / "manifest.json").read_bytes()),
    **JSON_HUGE,
    "list-10^6": Fault("huge", json_edit(setting("architecture.hidden", [16] * MILLION))),
    "wrong-type": Fault("wrong types", json_edit(setting("architecture.hidden", "wide"))),
    "out-of-range": Fault("out of range", json_edit(setting("architecture.hidden", [10**12]))),
    "non-finite": Fault("non-finite", json_edit(lambda c: c["normalisation"]["input_std"].__setitem__(0, float("nan")))),
    "duplicate-key": Fault("duplicate keys", duplicated("version", "0badcafe0bad")),
}
ALIASES = {
    "foreign-card": Fault("foreign format", lambda data, case: (case.version / "card.json").read_bytes()),
    **JSON_HUGE,
    "list-10^6": Fault("huge", text(lambda: json.dumps({f"a{k}": "0" for k in range(MILLION)}))),
    "wrong-type": Fault("wrong types", json_edit(setting("champion", 7))),
    "duplicate-key": Fault("duplicate keys", duplicated("champion", "0badcafe0bad")),
}
MCAP = {"foreign-mcap": Fault("foreign format", other_file("foreign.mcap"))}
SHARD = {"foreign-parquet": Fault("foreign format", other_file("foreign.parquet"))}
WEIGHTS = {"foreign-weights": Fault("foreign format", other_file("foreign.safetensors"))}


@dataclass(frozen=True)
class Target:
    """A command and the file of a case it reads; `partial`: faults after which it may read as far as intact (exit 0 with
    a counted warning); `valid`: faults that leave a file the command rightly reads (exit 0)."""

    file: Callable[[Case], Path]
    argv: Callable[[Case], list[str]]
    faults: dict[str, Fault]
    partial: frozenset[str] = field(default_factory=frozenset)
    valid: frozenset[str] = field(default_factory=frozenset)


def store_args(case: Case) -> list[str]:
    return ["--store", str(case.root / "store"), "--workers", "1"]


def build_from_log(case: Case) -> list[str]:
    return ["pipeline", "build-dataset", str(case.root / "recipe.yaml"), "--log", str(log_path(case)), "--no-synthetic",
            *store_args(case)]  # fmt: skip


def build_from_paper_text(case: Case) -> list[str]:
    return ["pipeline", "build-dataset", str(case.root / "recipe.yaml"), "--paper-txt", str(case.root / "samples.txt"),
            "--no-synthetic", *store_args(case)]  # fmt: skip


def fit_args(case: Case) -> list[str]:
    return ["training", "fit", "--dataset", case.dataset.name, "--config", str(case.root / "train.yaml"), "--store",
            str(case.root / "store"), "--registry", str(case.root / "models"), "--logs", str(case.root / "logs"), "--no-progress"]  # fmt: skip


def training_evaluate(case: Case) -> list[str]:
    return ["training", "evaluate", case.version.name, "--paper-txt", str(case.root / "samples.txt"),
            "--registry", str(case.root / "models")]  # fmt: skip


def replay_evaluate(case: Case, model: str | None = None) -> list[str]:
    return ["replay", "evaluate", "--model", model or case.version.name, "--data", str(case.root / "samples.txt"),
            "--registry", str(case.root / "models"), "--out", str(case.root / "out")]  # fmt: skip


def log_path(case: Case) -> Path:
    return case.root / "log.mcap"


def aliases(case: Case) -> Path:
    return case.root / "models" / "aliases.json"


LOG_PARTIAL = frozenset({"truncated-50%", "truncated-90%", "flipped-byte", "size-bomb-256MiB"})  # read as far as intact, counted
TARGETS = {
    "kinematics check": Target(
        lambda c: c.root / "robot.yaml", lambda c: ["kinematics", "check", str(c.root / "robot.yaml")], ROBOT
    ),
    "pipeline build-dataset RECIPE": Target(
        lambda c: c.root / "recipe.yaml",
        lambda c: ["pipeline", "build-dataset", str(c.root / "recipe.yaml"), *store_args(c)],
        RECIPE,
    ),
    "pipeline build-dataset --log": Target(
        log_path,
        build_from_log,
        MCAP,
        LOG_PARTIAL,
    ),
    "pipeline build-dataset --paper-txt": Target(
        lambda c: c.root / "samples.txt",
        build_from_paper_text,
        PAPER,
    ),
    "training fit --config": Target(lambda c: c.root / "train.yaml", fit_args, TRAIN),
    "training fit (manifest)": Target(lambda c: c.dataset / "manifest.json", fit_args, MANIFEST),
    "training fit (shard)": Target(lambda c: c.shard, fit_args, SHARD),
    "training evaluate (card)": Target(lambda c: c.version / "card.json", training_evaluate, CARD),
    "training evaluate (weights)": Target(lambda c: c.version / "model.safetensors", training_evaluate, WEIGHTS),
    "replay evaluate (card)": Target(lambda c: c.version / "card.json", replay_evaluate, CARD),
    "replay evaluate (weights)": Target(lambda c: c.version / "model.safetensors", replay_evaluate, WEIGHTS),
    "replay run": Target(
        log_path,
        lambda c: ["replay", "run", str(log_path(c)), "--registry", str(c.root / "models"), "--out", str(c.root / "out")],
        MCAP,
        LOG_PARTIAL,
    ),
    "recorder info": Target(  # it describes: a log cut to 10% is described as damaged, its unreadable bytes counted
        log_path,
        lambda c: ["recorder", "info", str(log_path(c))],
        MCAP,
        LOG_PARTIAL | {"truncated-10%"},
        frozenset({"foreign-mcap"}),
    ),
    "training list (aliases)": Target(
        aliases, lambda c: ["training", "list", "--registry", str(c.root / "models")], ALIASES, frozenset({"list-10^6"})
    ),  # aliases of versions the registry lacks: listed with a counted warning
    "training show champion (aliases)": Target(
        aliases,
        lambda c: ["training", "show", "champion", "--registry", str(c.root / "models")],
        ALIASES,
    ),
    "replay evaluate --model champion (aliases)": Target(aliases, lambda c: replay_evaluate(c, "champion"), ALIASES),
}
UNDETECTED_CUT = "cut inside the last column, the row still parses: text without an end marker or checksum cannot show the cut"
TRAILING_NULS = (
    "the good log followed by 256 MiB of NUL bytes is read in full, exit 0 without a word about the bytes after its end"
)
KNOWN = {  # failing cells, recorded in docs/reliability.md: strict xfails, so that a fix shows
    ("pipeline build-dataset --log", "a-folder"): "a folder is a folder of logs, here none: `nothing to build` without naming it",
    ("pipeline build-dataset --paper-txt", "truncated-10%"): UNDETECTED_CUT,
    ("pipeline build-dataset --paper-txt", "truncated-90%"): UNDETECTED_CUT,
}
CASES = [
    pytest.param(t, f, id=f"{t}: {f}", marks=[pytest.mark.xfail(strict=True, reason=KNOWN[t, f])] if (t, f) in KNOWN else [])
    for t, target in TARGETS.items()
    for f in {**GENERIC, **target.faults}
]


def snapshot(root: Path) -> dict[str, str]:
    """Every file, folder and link under `root`, hidden ones too; files by their sha256 (a huge one by its size, mtime
    and its first and last MiB)."""
    found = {}
    for where, names, files in os.walk(root):
        for name in names + files:
            path = Path(where, name)
            relative = str(path.relative_to(root))
            if path.is_symlink():
                found[relative] = f"link to {os.readlink(path)}"
            elif path.is_dir():
                found[relative] = "folder"
            else:
                found[relative] = _digest(path)
    return found


def _digest(path: Path) -> str:
    size = path.stat().st_size
    if size <= BIG_FILE_BYTES:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    with open(path, "rb") as stream:
        head = stream.read(1 << 20)
        stream.seek(-(1 << 20), os.SEEK_END)
        tail = stream.read()
    return f"{size} {path.stat().st_mtime_ns} {hashlib.sha256(head + tail).hexdigest()}"


def make_case(good: Path, tmp_path: Path, target: Target, fault: str) -> tuple[Case, Path]:
    case = Case(tmp_path / "case")
    shutil.copytree(good, case.root, symlinks=True)
    path = target.file(case)
    {**GENERIC, **target.faults}[fault].apply(path, case)
    return case, path


def names_the_file(line: str, path: Path) -> bool:
    """The line names the file by its path or its name, or (a file of a model version) its version folder."""
    return str(path) in line or path.name in line or str(path.parent) in line


def check_outcome(output: str, code: int, path: Path, partial: bool, valid: bool) -> str:
    """'' when the outcome keeps the promise, else what is wrong."""
    lines = [line for line in output.strip().splitlines() if line.strip()]
    if "Traceback" in output:
        return "traceback"
    if code == 0 and valid:
        return ""
    if code == 0:
        warned = [line for line in lines if ("warning" in line or "damaged" in line) and any(c.isdigit() for c in line)]
        if not partial:
            return "exit 0"
        return "" if warned and any(names_the_file(line, path) for line in warned) else "exit 0 without a counted warning"
    errors = [line for line in lines if line.startswith("Error:")]
    if not lines or not lines[-1].startswith("Error:"):
        return "the last line is no error line"
    if len(errors) != 1:
        return f"{len(errors)} error lines"
    if not names_the_file(lines[-1], path):
        return "the error line does not name the file"
    return ""


def unchanged(before: dict[str, str], after: dict[str, str], code: int, partial: bool) -> str:
    """'' when nothing there before changed and nothing new appeared (a partial read may add its outputs)."""
    changed = sorted(k for k in before if after.get(k) != before[k])
    added = sorted(set(after) - set(before))
    if code == 0 and partial:
        added = [k for k in added if not (k.startswith("store/") or k == "out" or k.startswith("out/"))]
    return f"changed {changed}, added {added}" if changed or added else ""


def invoke(argv: list[str]) -> tuple[int, str, BaseException | None, float]:
    started = time.perf_counter()
    result = CliRunner().invoke(MAINS[argv[0]], argv[1:])
    return result.exit_code, result.output, result.exception, time.perf_counter() - started


@pytest.mark.parametrize("target, fault", CASES)
def test_a_faulty_file_is_refused_in_one_line_naming_it_and_nothing_changes(good, tmp_path, target, fault):
    spec = TARGETS[target]
    case, path = make_case(good, tmp_path, spec, fault)
    before = snapshot(case.root)
    code, output, exception, seconds = invoke(spec.argv(case))
    partial = fault in spec.partial
    problems = [
        "" if isinstance(exception, SystemExit) or exception is None else f"raised {exception!r}",
        check_outcome(output, code, path, partial, fault in spec.valid),
        unchanged(before, snapshot(case.root), code, partial or fault in spec.valid),
        "" if seconds < GUARD_S else f"took {seconds:.1f} s",
    ]
    problems = [p for p in problems if p]
    RESULTS.setdefault((target, {**GENERIC, **spec.faults}[fault].kind), []).append((not problems, seconds))
    assert not problems, f"{problems}\n{output}"


REAL_RUNS = [
    ("kinematics check", "duplicate-key"),
    ("pipeline build-dataset --log", "flipped-byte"),
    ("training fit (manifest)", "truncated-50%"),
    ("replay evaluate (card)", "wrong-type"),
    ("replay run", "random-bytes"),
    ("recorder info", "flipped-byte"),
]


def closing_line(stdout: str, stderr: str, code: int) -> list[str]:
    """The last line of stderr after a failure (the error), else of stdout (the result)."""
    return (stderr if code else stdout).strip().splitlines()[-1:]


@pytest.mark.parametrize("target, fault", REAL_RUNS, ids=[f"{t}: {f}" for t, f in REAL_RUNS])
def test_a_real_run_gives_the_same_line(good, tmp_path, target, fault):
    """The in-process outcome (exit code and last line) is what a user's shell sees from the console command."""
    spec = TARGETS[target]
    case, _ = make_case(good, tmp_path, spec, fault)
    argv = spec.argv(case)
    done = subprocess.run([str(BIN / argv[0]), *argv[1:]], capture_output=True, text=True, timeout=120)
    shutil.rmtree(case.root)
    make_case(good, tmp_path, spec, fault)  # the same paths again
    result = CliRunner().invoke(MAINS[argv[0]], argv[1:])
    real = (done.returncode, closing_line(done.stdout, done.stderr, done.returncode))
    assert real == (result.exit_code, closing_line(result.stdout, result.stderr, result.exit_code)), done.stderr
    assert "Traceback" not in done.stderr


@pytest.fixture(scope="module", autouse=True)
def matrix_table():
    """After the module, the table of docs/reliability.md written to $CABLESQUAD_FAULT_MATRIX, when that is set."""
    yield
    out = os.environ.get("CABLESQUAD_FAULT_MATRIX")
    if out and RESULTS:
        Path(out).write_text(table(RESULTS))


def table(results: dict[tuple[str, str], list[tuple[bool, float]]]) -> str:
    """Command x fault class: passed / tried, and the slowest case's seconds."""
    kinds = list(dict.fromkeys(f.kind for f in [*GENERIC.values(), *(f for t in TARGETS.values() for f in t.faults.values())]))
    lines = ["| command | " + " | ".join(kinds) + " | slowest |", "| --- |" + " --- |" * (len(kinds) + 1)]
    for command in TARGETS:
        cells = [results.get((command, kind), []) for kind in kinds]
        slowest = max((s for c in cells for _, s in c), default=0.0)
        row = [f"{sum(ok for ok, _ in c)} / {len(c)}" if c else "" for c in cells]
        lines.append(f"| `{command}` | " + " | ".join(row) + f" | {slowest:.1f} s |")
    tried = sum(len(c) for c in results.values())
    passed = sum(ok for c in results.values() for ok, _ in c)
    return "\n".join(lines) + f"\n\n{passed} of {tried} cases passed\n"
