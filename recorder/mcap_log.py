"""MCAP writing for field logs: ROS 2 messages in CDR, self-describing metadata, split files.

`LogWriter` is one file; `LogSeries` rolls files over by size and duration as rosbag2 does,
repeating the robot attachment and run metadata in each so every file stands alone.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import mcap
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from recorder.cdr import ENCODERS
from recorder.log_format import ATTACHMENT_ROBOT, METADATA_END, METADATA_RUN, SCHEMAS, TOPIC_SCHEMAS


class LogWriter:
    """One MCAP file (ros2 profile, CDR messages). `flush()` closes the open chunk and fsyncs,
    bounding what a crash or power loss can take to what arrived since."""

    def __init__(
        self, path: Path, robot_yaml: bytes, run: dict[str, str], start_ns: int, topics: dict[str, str] = TOPIC_SCHEMAS
    ) -> None:
        self.path = path
        self.file = open(path, "xb")  # noqa: SIM115 (the writer owns its file; close() closes it)
        self.mcap = Writer(self.file, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD, enable_data_crcs=True)
        self.mcap.start(profile="ros2", library=f"cablesquad recorder, mcap {mcap.__version__}")
        schema_ids = {name: self.mcap.register_schema(name, SchemaEncoding.ROS2, text.encode()) for name, text in SCHEMAS.items()}
        self.channels = {
            topic: (self.mcap.register_channel(topic, MessageEncoding.CDR, schema_ids[schema]), ENCODERS[schema])
            for topic, schema in topics.items()
        }
        self.mcap.add_attachment(start_ns, start_ns, ATTACHMENT_ROBOT, "application/yaml", robot_yaml)
        self.mcap.add_metadata(METADATA_RUN, run)
        self.messages = 0
        self.flush()

    def write(self, topic: str, message: dict, log_time_ns: int, publish_time_ns: int) -> None:
        channel, encode = self.channels[topic]
        self.mcap.add_message(channel, log_time_ns, encode(message), publish_time_ns, self.messages)
        self.messages += 1

    def flush(self) -> None:
        self.mcap.flush()
        os.fsync(self.file.fileno())

    def size(self) -> int:
        return self.file.tell()

    def close(self, end: dict[str, str]) -> None:
        """Write the end-of-run metadata, the summary and the index, and close the file."""
        self.mcap.add_metadata(METADATA_END, end)
        self.mcap.finish()
        self.file.flush()
        os.fsync(self.file.fileno())
        self.file.close()


@dataclass(frozen=True)
class SplitPolicy:
    """Start a new file past this many bytes or seconds (0: never)."""

    max_bytes: int = 0
    max_seconds: float = 0.0


class LogSeries:
    """The files of one run: `<stem>_<n>.mcap` in `folder`, split by `policy`."""

    def __init__(self, folder: Path, stem: str, robot_yaml: bytes, run: dict[str, str], policy: SplitPolicy) -> None:
        self.folder, self.stem, self.robot_yaml, self.run, self.policy = folder, stem, robot_yaml, run, policy
        self.paths: list[Path] = []
        self.current: LogWriter | None = None
        self.opened_ns = 0

    def writer(self, now_ns: int) -> LogWriter:
        """The file to write to now, rolling over when the policy says so."""
        if self.current is not None and self._full(self.current, now_ns):
            self.current.close({"end_time_ns": str(now_ns), "continued_in": f"{self.stem}_{len(self.paths)}.mcap"})
            self.current = None
        if self.current is None:
            self.folder.mkdir(parents=True, exist_ok=True)  # with the first file, so a run refused before it leaves nothing
            path = self.folder / f"{self.stem}_{len(self.paths)}.mcap"
            run = {**self.run, "split_index": str(len(self.paths))}
            self.current = LogWriter(path, self.robot_yaml, run, now_ns)
            self.paths.append(path)
            self.opened_ns = now_ns
        return self.current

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


def run_metadata(**fields: object) -> dict[str, str]:
    """MCAP metadata values are strings: JSON-encode anything that is not one."""
    return {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in fields.items()}
