"""The dataset store: immutable versions named by their content hash.

A version is a folder `<store>/<id>/` with Parquet shards and `manifest.json`. It is built in
a hidden staging folder (`cablesquad.atomic`) and renamed into place only when complete, so an
interrupted build leaves nothing that looks like a version, and two builds at once cannot mix
their files.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from cablesquad.atomic import publish, remove_abandoned, require_writable, staged_file, staged_folder, writing_to
from cablesquad.errors import UserError
from cablesquad.jsonfile import from_json, to_json
from cablesquad.splits import LEGACY, SPLITS, split_name
from cablesquad.version import software_version
from kinematics.names import CONFIGURATION, LENGTHS, POSE
from kinematics.records import typed_field
from pipeline.recipe import Recipe, Stream
from pipeline.sources import Samples, field_samples, found_log_samples, paper_text_samples, to_paper_text, within_robot
from pipeline.synthetic import assign_splits, generate
from pipeline.table import merge_statistics, rows, write_shard

FORMAT = "cablesquad-dataset/2"  # 2: the split `val` is named `validation`
MARKER = ".cablesquad-store"
MANIFEST = "manifest.json"


class StoreError(UserError):
    """A store or version that cannot be used, with what is wrong."""


@dataclass(frozen=True)
class BuildOptions:
    logs: tuple[Path, ...] = ()
    found_logs: frozenset[Path] = frozenset()  # those of `logs` found in a folder: skipped when unusable, unless strict
    paper_files: tuple[Path, ...] = ()
    synthetic: bool = True
    max_field: int = 0  # 0: all
    field_weight: float = 1.0
    max_gap_s: float = 0.25
    strict: bool = False
    recalibrate: bool = False
    workers: int | None = None


class Store:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        if self.root.exists():
            if not self.root.is_dir():
                raise StoreError(f"{self.root} is not a folder")
            if not (self.root / MARKER).exists() and any(p.name not in (MARKER, "README.md") for p in self.root.iterdir()):
                raise StoreError(f"{self.root} is not a dataset store (no {MARKER}); choose an empty folder or a store")

    def _ensure(self) -> None:
        require_writable(self.root)
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / MARKER).touch()

    def build(self, recipe: Recipe, options: BuildOptions, progress: Callable[[int], None] | None = None) -> tuple[dict, bool]:
        """Build a version; returns its manifest and whether it is new (False: the same inputs
        were built before and the existing version stands). A store that cannot be written is refused before the build."""
        with writing_to(self.root):
            return self._build(recipe, options, progress)

    def _build(self, recipe: Recipe, options: BuildOptions, progress: Callable[[int], None] | None) -> tuple[dict, bool]:
        self._ensure()
        remove_abandoned(self.root)
        robot = recipe.robot()
        with staged_folder(self.root) as staging:
            shards = generate(recipe, staging, options.workers, progress) if options.synthetic else []
            inputs = []
            field = [
                (found_log_samples if p in options.found_logs else field_samples)(
                    p, robot, options.max_gap_s, options.strict, options.recalibrate
                )
                for p in options.logs
            ]
            inputs += [s.lineage for s in field]
            usable = [s for s in field if len(s.poses)]
            shards += self._field_shards(recipe, usable, options, staging)
            for path in options.paper_files:
                samples = within_robot(paper_text_samples(path), robot)
                inputs.append(samples.lineage)
                order = np.random.default_rng([recipe.seed, Stream.PAPER_TEXT]).permutation(len(samples.poses))
                split = assign_splits(order, len(samples.poses), recipe.split.fractions)
                table = rows(samples.q, samples.lengths, samples.poses, "paper-txt", Path(path).name, 0, 1.0, split)
                shards.append(write_shard(table, staging / f"paper-{len(inputs):05d}.parquet"))
            if not shards or not sum(s["rows"] for s in shards):
                raise StoreError(f"nothing to build: {_why_empty(options, inputs)}")
            manifest = _manifest(recipe, options, inputs, shards)
            (staging / MANIFEST).write_text(to_json(manifest))
            if not publish(staging, self.root / manifest["id"]):
                return self.manifest(manifest["id"]), False
            return manifest, True

    def _field_shards(self, recipe: Recipe, field: list[Samples], options: BuildOptions, staging: Path) -> list[dict]:
        """One shard per log; each log (one field run) lands whole in one split."""
        if not field:
            return []
        rng = np.random.default_rng([recipe.seed, Stream.FIELD])
        keep = [np.arange(len(s.poses)) for s in field]
        total = sum(len(k) for k in keep)
        if options.max_field and total > options.max_field:
            chosen = np.sort(rng.choice(total, options.max_field, replace=False))
            offsets = np.cumsum([0] + [len(k) for k in keep])
            keep = [chosen[(chosen >= a) & (chosen < b)] - a for a, b in itertools.pairwise(offsets)]
        splits = _group_splits([len(k) for k in keep], recipe.split.fractions, rng)
        out = []
        for index, (samples, rows_kept, split) in enumerate(zip(field, keep, splits)):
            if not len(rows_kept):
                continue
            run = samples.lineage["sha256"][:16]
            taken = slice(None) if len(rows_kept) == len(samples.poses) else rows_kept  # every row: views, not copies
            table = rows(
                samples.q[taken],
                samples.lengths[taken],
                samples.poses[taken],
                "field",
                f"log-{run}",
                samples.time_ns[taken],
                options.field_weight,
                np.full(len(rows_kept), split, dtype=object),
            )
            out.append(write_shard(table, staging / f"field-{index:05d}.parquet"))
        return out

    def versions(self, problems: list[str] | None = None) -> list[dict]:
        """Every version's manifest, by recipe name; a malformed one is left out and described
        in `problems` when that is given."""
        folders = (
            sorted(p for p in self.root.iterdir() if (p / MANIFEST).is_file() and not p.name.startswith("."))
            if self.root.exists()
            else []
        )
        found = []
        for folder in folders:
            try:
                found.append(read_manifest(folder))
            except StoreError as exc:
                if problems is not None:
                    problems.append(str(exc))
        return sorted(found, key=lambda m: m["recipe"]["name"])

    def resolve(self, prefix: str) -> Path:
        """The version folder of an id or a unique id prefix."""
        if not prefix or any(c not in "0123456789abcdef" for c in prefix):
            raise StoreError(f"{prefix!r} is not a dataset id (hexadecimal)")
        folders = [p for p in self.root.glob(f"{prefix}*") if p.is_dir()] if self.root.exists() else []
        matches = [p for p in folders if (p / MANIFEST).is_file()]
        if not matches and len(folders) == 1:
            raise StoreError(f"{folders[0] / MANIFEST}: missing or not a file; the version cannot be read")
        if not matches:
            raise StoreError(f"no dataset {prefix!r} in {self.root}")
        if len(matches) > 1:
            raise StoreError(f"{prefix!r} matches {len(matches)} datasets in {self.root}; give more of the id")
        return matches[0]

    def manifest(self, prefix: str) -> dict:
        return read_manifest(self.resolve(prefix))

    def table(self, prefix: str, split: str | None = None) -> pa.Table:
        """All shards of a version as one table (optionally only the rows of one split)."""
        table = self._read(prefix)
        return table if split is None else split_rows(table, split)

    def splits(self, prefix: str) -> dict[str, pa.Table]:
        """Every split of a version by its current name, from one read of the shards (a fit needs all of them)."""
        table = self._read(prefix)
        return {name: split_rows(table, name) for name in SPLITS}

    def _read(self, prefix: str) -> pa.Table:
        """Every shard of a version, each read and hashed once."""
        folder = self.resolve(prefix)
        shards = read_manifest(folder).get("shards")
        if not isinstance(shards, list) or not shards:
            raise StoreError(f"{folder / MANIFEST}: no list of shards")
        return pa.concat_tables([read_shard(folder, shard) for shard in shards])

    def export(self, prefix: str, fmt: str, out: Path, split: str | None = None) -> int:
        """Write a version (or one split) as paper-txt, csv or parquet; returns the rows written. The output is
        checked and opened before the version is read, so a refusal leaves none of pyarrow's reader threads
        running at exit (apache/arrow#34314: an abort at interpreter exit)."""
        self.resolve(prefix)
        if out.exists():
            raise StoreError(f"{out} exists; choose another path")
        if fmt not in ("paper-txt", "csv", "parquet"):
            raise StoreError(f"unknown export format {fmt!r}; expected paper-txt, csv or parquet")
        if not out.parent.is_dir():
            raise StoreError(f"{out.parent}: no such folder")
        with writing_to(out), staged_file(out) as staging:
            table = self.table(prefix, split)
            if fmt == "paper-txt":
                columns = {name: table.column(name).to_numpy() for name in table.column_names}
                q = np.column_stack([columns[c] for c in CONFIGURATION])
                lengths = np.column_stack([columns[c] for c in LENGTHS])
                poses = np.column_stack([columns[c] for c in POSE])
                np.savetxt(staging, to_paper_text(q, lengths, poses), fmt="%.12g")
            elif fmt == "csv":
                pacsv.write_csv(table, staging)
            else:
                pq.write_table(table, staging, compression="zstd")
        return table.num_rows


MANIFEST_FIELDS = (
    ("id", str),
    ("recipe.name", str),
    ("recipe.hash", str),
    ("robot.name", str),
    ("robot.hash", str),
    ("seed", int),
    ("code_version", str),
    ("rows", int),
    ("counts", dict),
    ("statistics", dict),
    ("inputs", list),
    ("shards", list),
)
INPUT_FIELDS = (("kind", str), ("path", str), ("sha256", str))


def _why_empty(options: BuildOptions, inputs: list[dict]) -> str:
    """Why a build has no rows, input by input, so the one line names the file that gave nothing."""
    reasons = ["no synthetic samples" + ("" if options.synthetic else " (--no-synthetic)")]
    reasons += [f"{i['path']}: {i.get('skipped') or 'no usable samples'}" for i in inputs]
    if not inputs:
        reasons.append("no field logs or paper files given (a --log folder without *.mcap files gives none)")
    return "; ".join(reasons)


def read_manifest(folder: Path) -> dict:
    """A version's manifest, refused unless it holds the fields the tools read, of their types,
    and names its own folder."""
    path = folder / MANIFEST
    try:
        manifest = from_json(path.read_text())
    except (ValueError, RecursionError) as exc:
        raise StoreError(f"{path}: not a valid manifest ({exc})") from None
    _check_fields(manifest, MANIFEST_FIELDS, path)
    for entry in manifest["inputs"]:
        _check_fields(entry, INPUT_FIELDS, path, "inputs[].")
    for name in ("counts", "statistics"):
        for key, value in manifest[name].items():
            if not (isinstance(value, dict) and all(isinstance(v, (int, float, type(None))) for v in value.values())):
                raise StoreError(f"{path}: not a valid manifest ({name}.{key} should map names to numbers, got {value!r})")
    manifest["counts"] = {source: _current_split_names(counts, path) for source, counts in manifest["counts"].items()}
    _check_rows(manifest, path)
    if manifest["id"] != folder.name:
        raise StoreError(f"{path}: not a valid manifest (it names version {manifest['id']!r} but lies in {folder.name!r})")
    return manifest


def _check_rows(manifest: dict, path: Path) -> None:
    """The manifest's row count is its shards' (an edited `rows` would misreport what a model was trained on)."""
    shard_rows = [shard.get("rows") if isinstance(shard, dict) else None for shard in manifest["shards"]]
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shard_rows):
        raise StoreError(f"{path}: not a valid manifest (every shard needs a count of its rows)")
    if manifest["rows"] != sum(shard_rows):
        raise StoreError(f"{path}: not a valid manifest (rows is {manifest['rows']}, its shards hold {sum(shard_rows)})")


def _current_split_names(counts: dict, path: Path) -> dict:
    """Counts per split under the splits' current names (manifests of format 1 say `val`)."""
    try:
        return {split_name(split): n for split, n in counts.items()}
    except UserError as exc:
        raise StoreError(f"{path}: not a valid manifest ({exc})") from None


def _check_fields(record: object, fields: tuple, path: Path, prefix: str = "") -> None:
    for dotted, kind in fields:
        typed_field(record, dotted, kind, prefix + dotted, source=f"{path}: not a valid manifest", error=StoreError)


def shard_path(folder: Path, entry: object) -> Path:
    """The file of a manifest's shard entry, refused unless it is a Parquet file directly in
    the version folder (a tampered or hostile manifest cannot make the store read anything else)."""
    name = entry.get("file") if isinstance(entry, dict) else None
    if not (isinstance(name, str) and name.endswith(".parquet") and Path(name).name == name and not name.startswith(".")):
        raise StoreError(f"{folder / MANIFEST}: shard {name!r} is not a Parquet file name in the version folder")
    path = folder / name
    if not path.is_file():
        raise StoreError(f"{path}: shard missing")
    return path


def read_shard(folder: Path, entry: dict) -> pa.Table:
    """A manifest's shard, parsed from the very bytes that matched the manifest's hash, so a shard changed since it
    was built (or while it is read) is refused."""
    path = shard_path(folder, entry)
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != entry.get("sha256"):
        raise StoreError(f"{path}: shard does not match its hash in the manifest (changed since it was built)")
    return pq.read_table(pa.BufferReader(data))


def split_rows(table: pa.Table, split: str) -> pa.Table:
    """The rows of one split, named as now or as before (shards of format 1 say `val`)."""
    name = split_name(split)
    names = [name, *(old for old, new in LEGACY.items() if new == name)]
    return table.filter(pc.is_in(table.column("split"), value_set=pa.array(names, pa.string())))


def _group_splits(sizes: list[int], fractions, rng: np.random.Generator) -> list[str]:
    """A split per group: groups in seeded random order fill train, then validation, then test, each
    up to its share of the samples."""
    total = sum(sizes)
    targets = np.cumsum(fractions) * total
    out = [""] * len(sizes)
    filled = 0
    for index in rng.permutation(len(sizes)):
        position = filled + sizes[index] / 2
        out[index] = SPLITS[int(np.searchsorted(targets, position, side="right").clip(0, 2))]
        filled += sizes[index]
    return out


def _manifest(recipe: Recipe, options: BuildOptions, inputs: list[dict], shards: list[dict]) -> dict:
    counts: dict[str, dict[str, int]] = {}
    for shard in shards:
        source = shard["file"].split("-")[0]
        for split, n in shard["splits"].items():
            counts.setdefault(source, {s: 0 for s in SPLITS})[split] += n
    robot = recipe.robot()
    manifest = {
        "format": FORMAT,
        "recipe": {"name": recipe.name, "hash": recipe.content_hash, "content": recipe.content()},
        "robot": {"name": robot.config.name, "hash": robot.content_hash},
        "seed": recipe.seed,
        "code_version": software_version(),
        "options": {
            "synthetic": options.synthetic,
            "max_field": options.max_field,
            "field_weight": options.field_weight,
            "max_gap_s": options.max_gap_s,
            "strict": options.strict,
            "recalibrate": options.recalibrate,
        },
        "inputs": inputs,
        "rows": sum(s["rows"] for s in shards),
        "counts": counts,
        "notes": split_notes(counts),
        "statistics": merge_statistics([s["stats"] for s in shards]),
        "shards": [{k: v for k, v in s.items() if k != "stats"} for s in shards],
    }
    manifest["id"] = content_id(manifest)
    return manifest


def split_notes(counts: dict[str, dict[str, int]]) -> list[str]:
    """What a user must know about where the field rows went: each log lands whole in one split, so a few logs can
    leave validation or test without any, and the field error is then measured on synthetic rows only."""
    field = counts.get("field", {})
    empty = [split for split in SPLITS if split != "train" and not field.get(split)]
    if not sum(field.values()) or not empty:
        return []
    held = ", ".join(f"{split} ({n:,} rows)" for split, n in field.items() if n)
    return [
        f"no field rows in {' and '.join(empty)}: each log lands whole in one split and these logs' field rows went to "
        f"{held}; add logs (or runs split into more files) for a field error measured on field data"
    ]


def content_id(manifest: dict) -> str:
    """sha256 of the manifest's canonical JSON, without the id itself, the code version (a checkout's version names its
    git commit; what the code made is in the shard hashes) and the notes (they follow from the counts)."""
    body = {k: v for k, v in manifest.items() if k not in ("id", "code_version", "notes")}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def diff(a: dict, b: dict) -> dict:
    """What changed from version a to version b: inputs, recipe, counts, column statistics."""
    inputs_a = {i["sha256"]: i for i in a["inputs"]}
    inputs_b = {i["sha256"]: i for i in b["inputs"]}
    recipe = {
        k: (a["recipe"]["content"].get(k), b["recipe"]["content"].get(k))
        for k in sorted(set(a["recipe"]["content"]) | set(b["recipe"]["content"]))
        if a["recipe"]["content"].get(k) != b["recipe"]["content"].get(k)
    }
    return {
        "inputs_added": [inputs_b[h]["path"] for h in inputs_b.keys() - inputs_a.keys()],
        "inputs_removed": [inputs_a[h]["path"] for h in inputs_a.keys() - inputs_b.keys()],
        "recipe": recipe,
        "robot": None if a["robot"]["hash"] == b["robot"]["hash"] else (a["robot"]["hash"], b["robot"]["hash"]),
        "rows": (a["rows"], b["rows"]),
        "counts": {
            source: (a["counts"].get(source), b["counts"].get(source))
            for source in sorted(set(a["counts"]) | set(b["counts"]))
            if a["counts"].get(source) != b["counts"].get(source)
        },
        "statistics": {
            name: {k: (a["statistics"][name].get(k), b["statistics"][name].get(k)) for k in ("mean", "std")}
            for name in a["statistics"]
            if a["statistics"][name] != b["statistics"].get(name)
        },
    }
