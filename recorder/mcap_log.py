"""MCAP writing for field logs: ROS 2 messages in CDR, self-describing metadata, split files.

`LogWriter` is one file; `LogSeries` rolls files over by size and duration as rosbag2 does,
repeating the robot attachment and run metadata in each so every file stands alone.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import mcap
import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer, Metadata
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import MCAP0_MAGIC, CompressionType

from recorder.cdr import ENCODERS
from recorder.log_format import (
    ATTACHMENT_ROBOT,
    METADATA_END,
    METADATA_RUN,
    SCHEMAS,
    TOPIC_SCHEMAS,
    TOPIC_TF_STATIC,
    static_transforms,
)
from recorder.mcap_batch import BatchWriter


class LogWriter:
    """One MCAP file (ros2 profile, CDR messages) with the channels `topics` names (topic: message type) and
    their schemas; with /tf_static among them, the static transforms are its first message. `flush()` closes the
    open chunk and fsyncs, bounding what a crash or power loss can take to what arrived since."""

    def __init__(
        self, path: Path, robot_yaml: bytes, run: dict[str, str], start_ns: int, topics: dict[str, str] = TOPIC_SCHEMAS
    ) -> None:
        self.path = path
        self.file = open(path, "xb")  # noqa: SIM115 (the writer owns its file; close() closes it)
        self.mcap = BatchWriter(self.file, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD, enable_data_crcs=True)
        self.mcap.start(profile="ros2", library=f"cablesquad recorder, mcap {mcap.__version__}")
        used = set(topics.values())
        schema_ids = {
            name: self.mcap.register_schema(name, SchemaEncoding.ROS2, text.encode())
            for name, text in SCHEMAS.items()
            if name in used
        }
        self.channels = {
            topic: (self.mcap.register_channel(topic, MessageEncoding.CDR, schema_ids[schema]), ENCODERS[schema])
            for topic, schema in topics.items()
        }
        self.mcap.add_attachment(start_ns, start_ns, ATTACHMENT_ROBOT, "application/yaml", robot_yaml)
        self.mcap.add_metadata(METADATA_RUN, run)
        self.messages = 0
        self.flushed_bytes = 0
        if TOPIC_TF_STATIC in topics:  # in every file, so each one places its frames alone
            self.write(TOPIC_TF_STATIC, static_transforms(start_ns), start_ns, start_ns)
        self.flush()

    def write(self, topic: str, message: dict, log_time_ns: int, publish_time_ns: int) -> None:
        """Encode `message` for `topic`'s channel and add it (the recorder's path: two per frame)."""
        channel, encode = self.channels[topic]
        self.mcap.add_message(channel, log_time_ns, encode(message), publish_time_ns, self.messages)
        self.messages += 1

    def write_batch(self, channels: np.ndarray, times_ns: np.ndarray, datas: Sequence[bytes]) -> None:
        """Messages already in CDR, in order, on channels of `channels`, logged and published at `times_ns`, added at
        once (`BatchWriter.add_messages`): the file as many `add_message` calls write."""
        self.mcap.add_messages(channels, times_ns, datas, self.messages + np.arange(len(datas)))
        self.messages += len(datas)

    def flush(self) -> None:
        self.mcap.flush()
        os.fsync(self.file.fileno())
        self.flushed_bytes = self.file.tell()

    def size(self) -> int:
        return self.file.tell()

    def close(self, end: dict[str, str]) -> None:
        """Write the end-of-run metadata, the summary and the index, and close the file."""
        self.mcap.add_metadata(METADATA_END, end)
        self.mcap.finish()
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()

    def seal(self, end: dict[str, str]) -> bool:
        """After a failed write (disk full): cut the file back to its last flush and end it there, with the end-of-run
        metadata if it fits, else without; True when the file is then a valid MCAP (no summary: readers scan it).
        What the writer still buffers is sent to /dev/null, so it can never land after the end."""
        endings = [_ending(end), _ending(None)]
        fd = os.open(self.path, os.O_WRONLY)
        try:
            for ending in endings:
                os.ftruncate(fd, self.flushed_bytes)
                try:
                    os.pwrite(fd, ending, self.flushed_bytes)
                    os.fsync(fd)
                    return True
                except OSError:
                    continue
            os.ftruncate(fd, self.flushed_bytes)
            return False
        finally:
            os.close(fd)
            _discard(self.file)


def _ending(end: dict[str, str] | None) -> bytes:
    """The records that end a data section without a summary: the end-of-run metadata (when given), the data end
    record (no CRC), a footer pointing at no summary, and the closing magic."""
    builder = RecordBuilder()
    if end is not None:
        Metadata(METADATA_END, end).write(builder)
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return builder.end() + MCAP0_MAGIC


def _discard(file) -> None:
    """Close `file`, its descriptor first pointed at /dev/null, so bytes left in its buffer go nowhere."""
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, file.fileno())
    finally:
        os.close(null)
    file.close()


@dataclass(frozen=True)
class SplitPolicy:
    """Start a new file past this many bytes or seconds (0: never)."""

    max_bytes: int = 0
    max_seconds: float = 0.0


class LogSeries:
    """The files of one run: `<stem>_<n>.mcap` in `folder`, split by `policy`."""

    def __init__(
        self,
        folder: Path,
        stem: str,
        robot_yaml: bytes,
        run: dict[str, str],
        policy: SplitPolicy,
        refuse_file: Callable[[SplitPolicy], str | None] | None = None,
        topics: dict[str, str] = TOPIC_SCHEMAS,
    ) -> None:
        """`refuse_file`, when given, is asked before each split: a reason it returns keeps the run in its current file
        and is kept in `refused` (the recorder then stops). `topics`: the channels (topic: schema) of each file."""
        self.folder, self.stem, self.robot_yaml, self.run, self.policy = folder, stem, robot_yaml, run, policy
        self.topics = topics
        self.refuse_file = refuse_file
        self.refused: str | None = None
        self.paths: list[Path] = []
        self.current: LogWriter | None = None
        self.opened_ns = 0

    def writer(self, now_ns: int) -> LogWriter:
        """The file to write to now, rolling over when the policy says so (and `refuse_file` does not refuse)."""
        if self.current is not None and self.refused is None and self._full(self.current, now_ns):
            self.refused = self.refuse_file(self.policy) if self.refuse_file else None
            if self.refused is None:
                self.current.close({"end_time_ns": str(now_ns), "continued_in": f"{self.stem}_{len(self.paths)}.mcap"})
                self.current = None
        if self.current is None:
            self.folder.mkdir(parents=True, exist_ok=True)  # with the first file, so a run refused before it leaves nothing
            path = self.folder / f"{self.stem}_{len(self.paths)}.mcap"
            run = {**self.run, "split_index": str(len(self.paths))}
            try:
                self.current = LogWriter(path, self.robot_yaml, run, now_ns, self.topics)
            except OSError:
                path.unlink(missing_ok=True)  # a file that could not even take its header holds nothing
                raise
            self.paths.append(path)
            self.opened_ns = now_ns
        return self.current

    def written_bytes(self) -> int:
        """Bytes of the run's files so far (the current one up to where it is written)."""
        closed = sum(path.stat().st_size for path in self.paths[:-1] if path.exists())
        return closed + (self.current.size() if self.current is not None else 0)

    def _full(self, current: LogWriter, now_ns: int) -> bool:
        policy = self.policy
        too_big = policy.max_bytes and current.size() >= policy.max_bytes
        too_long = policy.max_seconds and (now_ns - self.opened_ns) >= policy.max_seconds * 1e9
        return bool(too_big or too_long)

    def flush(self) -> None:
        if self.current is not None:
            self.current.flush()

    def close(self, end: dict[str, str]) -> None:
        if self.current is not None:
            self.current.close(end)
            self.current = None

    def seal(self, end: dict[str, str]) -> bool:
        """End the current file at its last flush after a failed write (`LogWriter.seal`); True when it is valid."""
        if self.current is None:
            return True
        sealed, self.current = self.current.seal(end), None
        return sealed


def run_metadata(**fields: object) -> dict[str, str]:
    """MCAP metadata values are strings: JSON-encode anything that is not one."""
    return {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in fields.items()}
