"""Installed from a wheel, outside the checkout: the packaged configs and the data home carry a
user's journey from any folder (record, build, train, promote, replay, evaluate) with no path to
the source tree and no --store/--registry/--out given."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import pytest

from tests.pipeline.helpers import write_recipe
from tests.training.helpers import write_train_config

ROOT = Path(__file__).resolve().parent.parent


def _source_copy(target: Path) -> Path:
    """The checkout's files as git sees them (tracked and new, not ignored), so the build leaves
    nothing in the working tree."""
    listed = (
        subprocess.run(
            ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT, capture_output=True, check=True
        )
        .stdout.decode()
        .split("\0")
    )
    for name in filter(None, listed):
        source = ROOT / name
        if source.is_file():
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target / name)
    return target


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The bin folder of a fresh virtual environment with only the wheel installed; its
    dependencies come from this environment's site-packages, added by a .pth file (a .pth file
    there, such as the editable install's, is not run, so the wheel's own code is what imports)."""
    work = tmp_path_factory.mktemp("wheel")
    source = _source_copy(work / "source")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(work / "dist"),
            str(source),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    wheel = next((work / "dist").glob("cablesquad-*.whl"))
    venv = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    purelib = Path(
        subprocess.run(
            [str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    (purelib / "dependencies.pth").write_text(sysconfig.get_path("purelib") + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "--quiet", "--no-deps", str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    return venv / "bin"


def _outside(home: Path) -> dict[str, str]:
    """This environment without what would point Python at the checkout, with `home` as the data home."""
    return {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")} | {"CABLESQUAD_HOME": str(home)}


def _run(bin_dir: Path, cwd: Path, home: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = _outside(home)
    done = subprocess.run([str(bin_dir / args[0]), *args[1:]], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{' '.join(args)}\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
    return done


def test_the_installed_code_is_the_wheel(installed, tmp_path):
    probe = subprocess.run(
        [
            str(installed / "python"),
            "-c",
            "import kinematics, cablesquad.paths as p; "
            "print(kinematics.__file__); print(p.packaged_config('robot', 'paper-table3'))",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    assert all(str(ROOT) not in line and "site-packages" in line for line in probe), probe
    assert Path(probe[1]).is_file()


def _wait_ready(path: Path, recorder: subprocess.Popen, timeout: float = 60) -> int:
    """The UDP port from the recorder's ready file."""
    deadline = time.monotonic() + timeout
    while not path.is_file():
        assert recorder.poll() is None, recorder.communicate()
        assert time.monotonic() < deadline, "the recorder wrote no ready file"
        time.sleep(0.05)
    return next(entry["port"] for entry in json.loads(path.read_text())["listen"] if entry["transport"] == "udp")


def test_a_journey_from_another_folder_keeps_everything_in_the_data_home(installed, tmp_path):
    field, home = tmp_path / "field", tmp_path / "home"
    field.mkdir()
    assert "paper-table3" in _run(installed, field, home, "kinematics", "check", "paper-table3").stdout
    assert "converged" in _run(installed, field, home, "kinematics", "demo", "--points", "5").stdout

    env = _outside(home)
    recorder = subprocess.Popen(
        [
            str(installed / "recorder"),
            "record",
            "--udp-port",
            "0",
            "--ready-file",
            "ready.json",
            "--duration",
            "8",
            "--no-status",
            "--bridge",
            "B7",
        ],
        cwd=field,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    port = _wait_ready(field / "ready.json", recorder)
    _run(installed, field, home, "recorder", "simulate", "--to", f"127.0.0.1:{port}", "--trajectory", "walk", "--duration", "3")
    out, err = recorder.communicate(timeout=60)
    assert recorder.returncode == 0, err
    logs = sorted((home / "logs").glob("*.mcap"))
    assert len(logs) == 1, (out, err)
    _run(installed, field, home, "recorder", "info", str(logs[0]))

    write_recipe(field, "recipe", robot="paper-table3", configurations__count=20)  # the packaged robot, by name
    write_train_config(field, "train", trainer__max_epochs=3)
    dataset = _run(installed, field, home, "pipeline", "build-dataset", "recipe.yaml", "--log", str(logs[0])).stdout.split()[-1]
    assert (home / "datasets" / dataset / "manifest.json").is_file()
    _run(installed, field, home, "training", "fit", "--dataset", dataset, "--config", "train.yaml", "--promote", "--no-progress")
    assert "champion" in (home / "models" / "aliases.json").read_text()
    _run(installed, field, home, "replay", "run", str(logs[0]), "--model", "champion")
    replay = home / "replays" / logs[0].stem
    for name in ("replay.rrd", "estimates.mcap", "samples.parquet", "summary.json", "errors.png"):
        assert (replay / name).is_file(), name
    evaluated = _run(
        installed, field, home, "replay", "evaluate", "--model", "champion", "--data", dataset, "--split", "test", "--json"
    )
    assert json.loads(evaluated.stdout)["samples"] > 0
    assert sorted(p.name for p in field.iterdir()) == ["ready.json", "recipe.yaml", "train.yaml"]
