"""Every command line of the README and docs/ run, in the order a new user meets them, in a
sandbox with small sizes: a documented command that stopped working fails here.

The sandbox is a folder with a copy of `configs/` in which the recipes and training configs are
small ones under the same names, so most lines run verbatim. What is changed, and why:

- placeholders: `<id>` (and `<dataset id>`, `<id of the paper recipe>`) is the id the latest
  build printed, `<id-a>` the first build's, `<id-b>` the latest's; `<version>` and `3f2a9c` the
  latest model; `LOG` and the log file names of the examples the journey's recorded log;
  `samples.txt` the file `pipeline export` wrote;
- an option or argument whose default is a packaged config (a recipe, a training config) is
  given the sandbox's file of that name, so the small configs are used; stores, registries and
  outputs go to the test's own data home ($CABLESQUAD_HOME, tests/conftest.py);
- `recorder record` runs in the background on a free port until its `recorder simulate` line
  has sent (3 s instead of 30), which is sent to that port instead of the example address; the
  authenticated run writes to `logs-auth/` so the journey's `logs/run_*_0.mcap` stays one file.

The lines in NOT_RUN cannot run here; each says where what it does is tested instead.
"""

from __future__ import annotations

import re
import secrets
import shlex
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import click
import yaml

from cablesquad.cli import ConfigFile
from testkit.recorder import start_recorder
from tests.pipeline.helpers import write_recipe
from tests.test_docs_commands import COMMANDS, ROOT, _groups
from tests.training.helpers import SMALL_TRAIN

BIN = Path(sys.executable).parent
NOT_RUN = {
    "replay run LOG --model 3f2a9c --baseline --spawn": "opens a viewer window; tests/replay/test_view.py reads recordings back",
    "replay run LOG --serve": "serves until Ctrl-C; tests/replay/test_view.py serves a recording and connects to it",
    "recorder record --out logs --estimate --view spawn": "opens a viewer window, with a champion the journey has not "
    "made yet; tests/recorder/test_live_view.py runs --estimate --view FILE.rrd and a spawn without a viewer",
    "training fit --dataset <id> --devices 2 --strategy ddp": "two DDP processes: tests/training/test_fit.py runs them",
    "training fit --dataset <id> --devices 4 --num-nodes 2 --strategy ddp": "needs two machines",
}
SIMULATED_S = "3"


def journey() -> list[tuple[str, str]]:
    """(page, line) of every documented command, README first; diagram labels left out."""
    return [(page, line) for page, line in COMMANDS if "─" not in line and line not in NOT_RUN]


class Sandbox:
    """The folder the journey runs in, and what its commands printed that later ones refer to."""

    def __init__(self, root: Path) -> None:
        self.root = root
        shutil.copytree(ROOT / "configs", root / "configs")
        for name in ("paper", "paper-wide", "envelope", "demo"):
            recipe = yaml.safe_load(write_recipe(root, name, configurations__count=12, poses__per_configuration=40).read_text())
            recipe["robot"] = "../robot/paper-table3.yaml"
            (root / "configs" / "dataset" / f"{name}.yaml").write_text(yaml.safe_dump(recipe))
        for name in ("default", "paper", "demo"):
            (root / "configs" / "train" / f"{name}.yaml").write_text(yaml.safe_dump(SMALL_TRAIN))
        (root / "squad.key").write_text(secrets.token_hex(32))  # what `openssl rand -hex 32` writes
        self.ids: list[str] = []
        self.version = ""
        self.recorder: subprocess.Popen | None = None
        self.port = 0

    def argv(self, line: str) -> list[str]:
        """The documented line made runnable here (see the module docstring)."""
        log = next(iter(sorted((self.root / "logs").glob("run_*_0.mcap"))), None)
        for placeholder, value in (
            ("<id-a>", self.ids[:1]),
            ("<id-b>", self.ids[-1:]),
            ("<dataset id>", self.ids[-1:]),
            ("<id of the paper recipe>", self.ids[-1:]),
            ("<id>", self.ids[-1:]),
            ("<version>", [self.version]),
            ("3f2a9c", [self.version]),
            ("samples.txt", ["envelope.txt"]),
        ):
            line = line.replace(placeholder, value[0] if value else placeholder)
        words = shlex.split(line)
        words = [str(log) if log and (w == "LOG" or re.fullmatch(r"logs/run_[\d*_]+\.mcap", w)) else w for w in words]
        command = _groups()[words[0]].commands[words[1]]
        given = {w.split("=", 1)[0] for w in words[2:]}
        positional = [w for w in words[2:] if not w.startswith("-")]
        for param in command.params:
            if not (isinstance(param.type, ConfigFile) and isinstance(param.default, str)):
                continue
            inside = str(self.root / "configs" / param.type.kind / f"{param.default}.yaml")
            if isinstance(param, click.Argument) and not positional:
                words.append(inside)
            elif isinstance(param, click.Option) and not given & set(param.opts):
                words += [param.opts[0], inside]
        return [str(BIN / words[0]), *words[1:]]

    def run(self, page: str, line: str) -> None:
        argv = self.argv(line)
        if argv[1] == "record":
            self.start_recorder(argv)
            return
        if argv[1] == "simulate":
            argv = self.to_recorder(argv)
        done = subprocess.run(argv, cwd=self.root, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, f"{page}: `{line}` failed:\n{done.stderr[-3000:]}"
        if argv[1] == "simulate":
            self.stop_recorder(page, line)
        if argv[1] == "build-dataset":
            self.ids.append(done.stdout.split()[-1])
        if argv[1] == "fit":
            self.version = done.stdout.split()[-1]

    def start_recorder(self, argv: list[str]) -> None:
        if "--auth-key-file" in argv:
            if "--out" in argv:
                del argv[argv.index("--out") : argv.index("--out") + 2]
            argv += ["--out", "logs-auth"]
        started = start_recorder(*argv[2:], "--udp-port", "0", "--no-status", cwd=self.root)
        self.recorder, self.port = started.process, started.addresses["udp"][1]

    def to_recorder(self, argv: list[str]) -> list[str]:
        if "--to" in argv:
            del argv[argv.index("--to") : argv.index("--to") + 2]
        if "--duration" in argv:
            del argv[argv.index("--duration") : argv.index("--duration") + 2]
        return [*argv, "--to", f"127.0.0.1:{self.port}", "--duration", SIMULATED_S]

    def stop_recorder(self, page: str, line: str) -> None:
        self.recorder.send_signal(signal.SIGINT)
        out, err = self.recorder.communicate(timeout=60)
        assert self.recorder.returncode == 0 and "wrote " in out, f"{page}: the recorder before `{line}` failed:\n{err}"
        assert "tracker: received" in err and "_mac" not in err, err  # the frames arrived; with a key, all carried a valid MAC
        self.recorder = None


def test_every_documented_command_runs(tmp_path):
    sandbox = Sandbox(tmp_path / "sandbox")
    for page, line in journey():
        sandbox.run(page, line)
    assert len(journey()) + len(NOT_RUN) == len([c for c in COMMANDS if "─" not in c[1]])
    assert sandbox.ids and sandbox.version
