"""Faulty and hostile data sources: a folder of logs holding files that are no usable log, paper text
out of range or empty, the exported CSV read back, training weights that are no number, JSON without NaN."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from cablesquad.jsonfile import to_json
from pipeline.sources import SourceError, paper_text_samples
from pipeline.store import Store
from tests.pipeline.helpers import write_recipe

BIN = Path(sys.executable).parent
GOOD_ROW = "10 20 30 40 0 74 164.1 88.3 33.1 45 5 6 7"


def pipeline(*args):
    return subprocess.run([str(BIN / "pipeline"), *map(str, args)], capture_output=True, text=True, timeout=120)


def foreign_mcap(path: Path) -> Path:
    """A valid MCAP file written by another tool: a JSON channel, no run metadata, no robot attachment."""
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema = writer.register_schema(name="other", encoding="jsonschema", data=b"{}")
        channel = writer.register_channel(topic="/other", message_encoding="json", schema_id=schema)
        for k in range(5):
            writer.add_message(channel, log_time=k, publish_time=k, data=json.dumps({"k": k}).encode())
        writer.finish()
    return path


@pytest.fixture
def mixed_folder(tmp_path, field_logs) -> tuple[Path, list[Path]]:
    """One good log beside three files that are no usable log: a foreign MCAP, 8 bytes, text."""
    folder = tmp_path / "logs"
    folder.mkdir()
    shutil.copy(field_logs["walk"], folder / "good.mcap")
    bad = [foreign_mcap(folder / "foreign.mcap"), folder / "short.mcap", folder / "text.mcap"]
    bad[1].write_bytes(b"\x89MCAP0\r\n")
    bad[2].write_text("not a log\n" * 20)
    return folder, bad


def test_a_log_folder_with_unusable_files_is_built_with_each_skipped_and_named(tmp_path, mixed_folder):
    folder, bad = mixed_folder
    store = tmp_path / "store"
    built = pipeline("build-dataset", write_recipe(tmp_path), "--log", folder, "--no-synthetic", "--store", store)
    assert built.returncode == 0, built.stderr
    warned = [line for line in built.stderr.splitlines() if line.startswith("warning: skipped ")]
    assert sorted(line.split(": ")[1].removeprefix("skipped ") for line in warned) == sorted(map(str, bad))
    assert "warning: 3 of 4 logs skipped" in built.stderr
    manifest = Store(store).manifest(built.stdout.strip())
    skipped = {entry["path"]: entry["skipped"] for entry in manifest["inputs"] if entry.get("skipped")}
    assert sorted(skipped) == sorted(map(str, bad)) and "no run metadata" in skipped[str(bad[0])]
    assert all(line.endswith(skipped[path]) for line, path in zip(sorted(warned), sorted(skipped)))
    used = [entry for entry in manifest["inputs"] if not entry.get("skipped")]
    assert len(used) == 1 and used[0]["samples"] == manifest["rows"] > 10


@pytest.mark.parametrize("how", ["strict", "named"])
def test_an_unusable_log_is_refused_with_strict_or_when_named(tmp_path, mixed_folder, how):
    folder, bad = mixed_folder
    store = tmp_path / "store"
    logs = ["--log", folder, "--strict"] if how == "strict" else ["--log", folder / "good.mcap", "--log", bad[0]]
    refused = pipeline("build-dataset", write_recipe(tmp_path), *logs, "--no-synthetic", "--store", store)
    assert refused.returncode == 1
    assert refused.stderr.splitlines() == [f"Error: {bad[0]}: " + refused.stderr.split(f"{bad[0]}: ", 1)[1].strip()]
    assert "no run metadata" in refused.stderr
    assert not store.exists() or [p.name for p in store.iterdir()] == [".cablesquad-store"]


@pytest.mark.parametrize("weight", ["-1", "0", "nan", "inf"])
def test_a_field_weight_that_is_not_a_finite_positive_number_is_refused(tmp_path, weight):
    refused = pipeline("build-dataset", write_recipe(tmp_path), "--field-weight", weight, "--store", tmp_path / "store")
    assert refused.returncode == 1 and "Traceback" not in refused.stderr
    assert refused.stderr.strip() == f"Error: --field-weight must be a finite number above 0, got {float(weight)}"
    assert not (tmp_path / "store").exists()


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "empty: no rows of the 13 paper columns"),
        ("\n# only a comment\n\n", "empty: no rows of the 13 paper columns"),
        (
            f"{GOOD_ROW}\n{GOOD_ROW.replace('10 ', '1e300 ', 1)}\n",
            "line 2, column 1 (l1): 1e+300 cm is outside the plausible range",
        ),
        (
            GOOD_ROW.replace(" 5 6 7", " 1e6 6 7"),
            "line 1, column 11 (x): 1e+06 cm is outside the plausible range -10000 to 10000 cm",
        ),
        (GOOD_ROW.replace("10 ", "-3 ", 1), "line 1, column 1 (l1): -3 cm is outside the plausible range 0 to 10000 cm"),
        (GOOD_ROW.replace("33.1", "1e9"), "line 1, column 9 (alpha): 1e+09 deg is outside the plausible range -360 to 360 deg"),
        (
            f"# header comment\n\n{GOOD_ROW}\n{GOOD_ROW.replace('88.3', 'nan')}\n",
            "line 4, column 8 (u4): nan is not a finite number",
        ),
        (GOOD_ROW.replace("45", "1e400"), "line 1, column 10 (beta): inf is not a finite number"),
        (f"{GOOD_ROW}\n{GOOD_ROW.replace('40', 'forty')}\n", "line 2, column 4: 'forty' is not a number"),
        (f"{GOOD_ROW}\n1 2 3\n", "line 2: expected 13 columns, got 3"),
        ("l1,l2,x\n1,2,3\n", "line 1: the header row lacks the columns l3, l4, u1"),
        (
            ",".join(("l1", "l2", "l3", "l4", "u1", "u2", "u3", "u4", "alpha", "beta", "x", "y", "phi")),
            "no rows after the header row",
        ),
    ],
)
def test_paper_text_out_of_range_non_finite_or_empty_is_refused_by_line_and_column(tmp_path, text, message):
    path = tmp_path / "rows.txt"
    path.write_text(text)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an empty file used to leak numpy's "input contained no data"
        with pytest.raises(SourceError, match="^" + str(path).replace(".", r"\.") + ": ") as refused:
            paper_text_samples(path)
    assert message in str(refused.value)


def test_the_exported_csv_reads_back_as_the_same_samples(tmp_path):
    store = tmp_path / "store"
    recipe = write_recipe(tmp_path, configurations__count=10, poses__per_configuration=10)
    dataset = pipeline("build-dataset", recipe, "--store", store, "--workers", "1").stdout.strip()
    csv = tmp_path / "test.csv"
    assert pipeline("export", dataset, "--format", "csv", "--split", "test", "--out", csv, "--store", store).returncode == 0
    table = Store(store).table(dataset, "test")
    samples = paper_text_samples(csv)
    assert samples.lineage["kind"] == "csv" and samples.lineage["samples"] == table.num_rows == 10
    for names, values in ((("l1", "l2", "l3", "l4"), samples.lengths), (("u1", "u2", "u3", "u4", "alpha", "beta"), samples.q)):
        assert np.array_equal(values, np.column_stack([table.column(n).to_numpy() for n in names]))
    assert np.array_equal(samples.poses, np.column_stack([table.column(n).to_numpy() for n in ("x", "y", "phi")]))
    again = pipeline("build-dataset", recipe, "--no-synthetic", "--paper-txt", csv, "--store", store)
    assert again.returncode == 0, again.stderr
    assert Store(store).manifest(again.stdout.strip())["rows"] == 10


def test_json_the_project_writes_refuses_non_finite_numbers(tmp_path):
    with pytest.raises(ValueError, match=r"not JSON compliant: nan \(at \['statistics'\]\['x'\]\['mean'\]\)"):
        to_json({"rows": 3, "statistics": {"x": {"mean": float("nan")}}})
    with pytest.raises(ValueError, match=r"inf \(at \['metrics'\]\[1\]\)"):
        to_json({"metrics": [1.0, float("inf")]})
    assert json.loads(to_json({"b": 1, "a": [0.5]})) == {"a": [0.5], "b": 1}
