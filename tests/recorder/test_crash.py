"""kill -9 at random moments: after `recorder recover`, nothing older than the last second is lost."""

from __future__ import annotations

import subprocess
import threading
import time

import numpy as np
import pytest
from mcap.opcode import Opcode
from mcap.writer import Writer

from kinematics.robot import Robot
from recorder.reader import raw_frames
from recorder.salvage import MAGIC, RECORD_HEAD, salvage, write_salvage
from recorder.simulate import CLEAN, DEFAULT_RATES, make_truth, schedule, send
from recorder.wire import Frame, decode
from tests.conftest import PAPER_YAML
from tests.recorder.helpers import BIN, RecorderProcess

LOSS_BOUND_S = 1.0  # the recorder flushes and fsyncs every second


KILL_WINDOW_S = (0.2, 3.0)  # from before the first flush to a few flushes in


@pytest.mark.parametrize("kills", [6, pytest.param(20, marks=pytest.mark.soak)])
def test_kill_9_at_random_moments_then_recover_keeps_everything_older_than_a_second(tmp_path, kills):
    """One loop, one recorder per kill, each sent the same stream and killed at a moment drawn
    from KILL_WINDOW_S (seeded, so a failure names a moment that can be replayed). The suite
    kills six times; `make soak` twenty."""
    robot = Robot.from_yaml(PAPER_YAML)
    frames = schedule(robot, make_truth(robot, "line", KILL_WINDOW_S[1] + 0.5, seed=1), CLEAN, DEFAULT_RATES, 1, time.time_ns())
    moments = np.random.default_rng(2026).uniform(*KILL_WINDOW_S, kills)
    for attempt, moment in enumerate(moments):
        folder = tmp_path / f"kill{attempt}"
        recorder = RecorderProcess(folder)
        started = time.monotonic()
        until_kill = [f for f in frames if f.send_s < moment + 0.2]
        sender = threading.Thread(target=send, args=(until_kill, recorder.addresses["udp"], "udp", 1.0), daemon=True)
        sender.start()
        time.sleep(max(0.0, started + moment - time.monotonic()))
        recorder.kill()
        killed = time.monotonic() - started
        sender.join(timeout=10)

        run = subprocess.run([str(BIN / "recorder"), "recover", str(recorder.log)], capture_output=True, text=True, timeout=60)
        assert run.returncode == 0, f"kill {attempt} at {moment:.2f} s: {run.stderr}"
        recovered = recorder.log.with_suffix(".recovered.mcap")
        assert salvage(recovered).complete
        kept = {(d.source.id, d.sequence) for d in (decode(b) for _, b in raw_frames(recovered)) if isinstance(d, Frame)}
        # Send offsets are relative to the sender's start, which follows `started` by a few ms at most.
        old = [decode(f.frame) for f in frames if f.send_s < killed - LOSS_BOUND_S - 0.1]
        missing = [(f.source.name, f.sequence) for f in old if (f.source.id, f.sequence) not in kept]
        assert not missing, f"kill {attempt} at {moment:.2f} s lost {len(missing)} frames older than 1 s, e.g. {missing[:5]}"


def test_a_chunk_cut_short_gives_back_its_complete_blocks(tmp_path):
    """A log truncated inside a large chunk: the messages of the chunk's complete compressed
    blocks are rescued and the result is a valid MCAP."""

    path = tmp_path / "big.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=64 * 1024 * 1024)
        writer.start()
        schema = writer.register_schema("blob", "", b"")
        channel = writer.register_channel("/blob", "raw", schema)
        rng = np.random.default_rng(0)
        for i in range(20000):
            writer.add_message(channel, i, rng.integers(0, 4, 64, dtype=np.uint8).tobytes(), i)
        writer.finish()
    data = path.read_bytes()
    pos = len(MAGIC)
    while data[pos] != Opcode.CHUNK:
        pos += RECORD_HEAD.size + RECORD_HEAD.unpack_from(data, pos)[1]
    chunk_length = RECORD_HEAD.unpack_from(data, pos)[1]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: pos + chunk_length // 2])
    found = salvage(cut)
    assert not found.complete
    assert 0 < found.partial_chunk_messages < 20000
    assert [m.log_time for m in found.messages] == list(range(len(found.messages)))
    out = tmp_path / "cut.recovered.mcap"
    write_salvage(found, out)
    assert salvage(out).complete and len(salvage(out).messages) == len(found.messages)
