"""The log reader other packages use: a log's configuration and reference-pose streams as
arrays, and their synchronisation onto a common timeline without inventing samples. An intact log
is read through its index (recorder/indexed.py), any other as far as salvage reads it; only the
topics asked for are decoded, the project's own types by fixed layout (recorder/cdr_decode.py)."""

from __future__ import annotations

import warnings
from array import array
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np
from mcap.records import Attachment, Channel, Metadata, Schema
from mcap_ros2.decoder import DecoderFactory

from cablesquad.errors import UserError
from recorder.batch import MessageBatch
from recorder.cdr_decode import FLOAT_BLOCKS, Columns, decode_columns, decoder_for, is_ours, one_column
from recorder.indexed import open_indexed
from recorder.ingest import CLOCK_JUMP_NS
from recorder.log_format import (
    ATTACHMENT_ROBOT,
    JOINT_NAMES,
    METADATA_RUN,
    TOPIC_JOINTS,
    TOPIC_RAW,
    TOPIC_REFERENCE,
    TOPIC_SCHEMAS,
    stamp_ns,
)
from recorder.salvage import Salvage, salvage

REFERENCE = "reference"  # the reference tracker's poses, beside the joint streams
STREAMS = (*JOINT_NAMES, REFERENCE)
T = TypeVar("T")
BACKWARDS_TOLERANCE_NS = CLOCK_JUMP_NS  # a step back in time smaller than a clock jump is network reordering


class DamagedLogWarning(UserWarning):
    """The log is damaged (not closed properly, a chunk unreadable); what is intact was read."""


@dataclass(frozen=True)
class LogStreams:
    """A log's measurements: per joint (l1..l4, u1..u4, alpha, beta) the times (ns, recorder
    clock, source clocks' offsets removed) and values in SI units; the reference poses."""

    path: Path
    run: dict[str, str]
    robot_yaml: bytes
    joints: dict[str, tuple[np.ndarray, np.ndarray]]
    reference_times: np.ndarray
    reference_poses: np.ndarray
    damaged: bool
    backwards: dict[str, tuple[int, float]] = field(default_factory=dict)  # stream: (left out, largest step back s)

    @property
    def has_reference(self) -> bool:
        return len(self.reference_times) > 0


def read_log(path: str | Path) -> LogStreams:
    """Open a log; a damaged one is read as far as it is intact, with a DamagedLogWarning. Only the
    joint and reference topics are decoded, some thousands of messages at a time, into arrays."""
    log, run, damage = open_recorded(Path(path))
    read = stream_pieces()
    for batch in iter_columns(log, (TOPIC_JOINTS, TOPIC_REFERENCE)):
        add_batch(batch, read)
    backwards: dict[str, tuple[int, float]] = {}
    streams: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name in STREAMS:
        pieces = read.pop(name)
        t, values = pieces.arrays()
        del pieces  # a stream copied below is then held twice at most, not every stream
        keep, step = forward_in_time(t)
        if not keep.all():
            backwards[name] = (int((~keep).sum()), step)
            t, values = t[keep], values[keep]
        streams[name] = _sorted(t, values)
    ref_times, ref_poses = streams.pop(REFERENCE)
    return LogStreams(
        log.path,
        run,
        robot_yaml(log),
        streams,
        ref_times,
        ref_poses.reshape(-1, 3),
        bool(damage),
        backwards,
    )


def stream_pieces() -> dict[str, _Pieces]:
    """Where each stream's readings gather as batches decode: JOINT_NAMES, and REFERENCE (x, y, phi)."""
    return {name: _Pieces() for name in JOINT_NAMES} | {REFERENCE: _Pieces(width=3)}


def add_batch(batch: list[tuple[str, Columns]], pieces: dict[str, _Pieces]) -> None:
    """One batch's joint and reference readings (from `iter_columns`) added to each stream's pieces, in log order."""
    for topic, (rows, template, stamps, values) in batch:
        if topic == TOPIC_REFERENCE:
            pose = np.column_stack([values[:, :2], 2.0 * np.arctan2(values[:, 5], values[:, 6])])
            pieces[REFERENCE].add(rows, stamps, pose)
            continue
        for k, name in enumerate(template.name[: values.shape[1]]):
            if name in JOINT_NAMES:
                pieces[name].add(rows, stamps, values[:, k])
    for stream in pieces.values():
        stream.end_batch()


def open_recorded(path: Path) -> tuple[LogFile, dict[str, str], list[str]]:
    """A log written by `recorder record`, its run metadata and its damage (also warned of, as a DamagedLogWarning);
    refused by name when no run metadata names its robot config."""
    log = open_log_file(path)
    damage = log.damage()
    if isinstance(log, Salvage) and damage:
        warnings.warn(f"{path}: {'; '.join(damage)}; {len(log.messages)} messages read", DamagedLogWarning, stacklevel=3)
    run = next((m.metadata for m in log.metadata if m.name == METADATA_RUN), None)
    if not run or "robot_config_hash" not in run:
        raise UserError(
            f"{path}: no run metadata naming its robot config (not a log written by `recorder record`, or damaged "
            "before its metadata; docs/log-format.md)"
        )
    return log, dict(run), damage


def robot_yaml(log: LogFile) -> bytes:
    """The robot file attached to the log (empty when there is none)."""
    return next((a.data for a in log.attachments if a.name == ATTACHMENT_ROBOT), b"")


class LogFile(Protocol):
    """What the reader needs of a log: its records outside the chunks, damage, and its messages of some channels."""

    @property
    def path(self) -> Path: ...

    @property
    def schemas(self) -> dict[int, Schema]: ...

    @property
    def channels(self) -> dict[int, Channel]: ...

    @property
    def metadata(self) -> list[Metadata]: ...

    @property
    def attachments(self) -> list[Attachment]: ...

    def damage(self) -> list[str]: ...

    def holds(self, topic: str) -> bool: ...

    def batches(self, channel_ids: set[int]) -> Iterator[MessageBatch]: ...


def open_log_file(path: Path) -> LogFile:
    """An intact log through its index (recorder/indexed.py), any other as far as salvage reads it."""
    return open_indexed(path) or salvage(path)


def forward_in_time(t_ns: np.ndarray, tolerance_ns: int = BACKWARDS_TOLERANCE_NS) -> tuple[np.ndarray, float]:
    """Which stamps (in log order) are not more than `tolerance_ns` before one already seen,
    and the largest step back in seconds when some are not. Small steps back are the network reordering frames
    and are kept; large ones are a clock that went back, whose samples would interleave two
    stretches of motion, so they are left out."""
    if not len(t_ns):
        return np.ones(0, dtype=bool), 0.0
    behind = np.maximum.accumulate(t_ns) - t_ns
    keep = behind <= tolerance_ns
    return keep, float(behind.max()) / 1e9 if not keep.all() else 0.0


def noting_damage(read: Callable[[Path], T], path: Path) -> tuple[T, list[str]]:
    """`read(path)` (a log opened), with the damage warnings returned as messages for the caller to report."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DamagedLogWarning)
        opened = read(path)
    return opened, [str(w.message) for w in caught if issubclass(w.category, DamagedLogWarning)]


def raw_frames(path: str | Path) -> list[tuple[int, bytes]]:
    """Every frame kept as received: (receive time ns, bytes), in log order."""
    return [(stamp_ns(m.receive_stamp), bytes(m.data)) for _, m in iter_decoded(open_log_file(Path(path)), (TOPIC_RAW,))]


def decode_topics(log: LogFile, topics: tuple[str, ...]) -> dict[str, list]:
    """Decoded ROS 2 messages of the given topics, per topic, in log order."""
    out: dict[str, list] = {}
    for topic, message in iter_decoded(log, topics):
        out.setdefault(topic, []).append(message)
    return out


def iter_decoded(log: LogFile, topics: tuple[str, ...]) -> Iterator[tuple[str, Any]]:
    """(topic, decoded message) of the given topics, in log order; only their messages are read and decoded,
    the project's own types by fixed layout (recorder/cdr_decode.py)."""
    channels = _channels_of(log, topics)
    decoders = _Decoders(log)
    for batch in log.batches(set(channels)):
        for channel_id, data in batch.messages():
            yield channels[channel_id].topic, decoders.of(channels[channel_id])(data)


def iter_columns(log: LogFile, topics: tuple[str, ...]) -> Iterator[list[tuple[str, Columns]]]:
    """Per batch (some thousands of messages), its messages of the given topics (joint states, reference
    poses) in groups of one layout, each group's rows being its messages' places in the batch; the
    project's own types are decoded a layout at a time."""
    channels = _channels_of(log, topics)
    decoders = _Decoders(log)
    for batch in log.batches(set(channels)):
        out = []
        for channel_id in np.unique(batch.channels).tolist():
            channel = channels[channel_id]
            decode, schema = decoders.of(channel), log.schemas[channel.schema_id]
            block = FLOAT_BLOCKS[_expected_type(log, channel, schema)]
            rows = np.flatnonzero(batch.channels == channel_id)
            if is_ours(schema):
                for columns in decode_columns(batch.buffer, batch.starts[rows], batch.lengths[rows], block, decode):
                    out.append((channel.topic, columns._replace(rows=rows[columns.rows])))
                continue
            for row in rows.tolist():
                start = int(batch.starts[row])
                message = decode(batch.buffer[start : start + int(batch.lengths[row])])
                out.append((channel.topic, one_column(row, message, block)))
        yield out


def _channels_of(log: LogFile, topics: tuple[str, ...]) -> dict[int, Channel]:
    return {c.id: c for c in log.channels.values() if c.topic in topics}


def _expected_type(log: LogFile, channel: Channel, schema: Schema) -> str:
    """The message type the log format gives the channel's topic, refused by name when the log holds another."""
    expected = TOPIC_SCHEMAS[channel.topic]
    if schema.name != expected:
        raise UserError(f"{log.path}: topic {channel.topic} holds {schema.name}; expected {expected} (docs/log-format.md)")
    return expected


class _Decoders:
    """Each channel's decoder, made when its first message is read."""

    def __init__(self, log: LogFile) -> None:
        self.log, self.factory = log, DecoderFactory()
        self.made: dict[int, Callable[[bytes], Any]] = {}

    def of(self, channel: Channel) -> Callable[[bytes], Any]:
        if channel.id not in self.made:
            self.made[channel.id] = _decoder(self.factory, channel, self.log)
        return self.made[channel.id]


class _Pieces:
    """One stream's readings as batches decode them, each batch's put in log order when it ends and
    appended to growing arrays (no list of pieces to join at the end, which would double the memory)."""

    def __init__(self, width: int = 0) -> None:
        self.width = width  # values per reading; 0 for a scalar stream
        self.batch: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # places in the batch, stamps, values
        self.stamps = array("q")
        self.values = array("d")

    def add(self, places: np.ndarray, stamps: np.ndarray, values: np.ndarray) -> None:
        self.batch.append((places, stamps, values))

    def end_batch(self) -> None:
        """The batch's readings in log order (a message's readings of one stream in the order it holds them)."""
        if not self.batch:
            return
        places, stamps, values = (np.concatenate(part) for part in zip(*self.batch))
        order = np.argsort(places, kind="stable")
        self.stamps.frombytes(stamps[order].astype(np.int64).tobytes())
        self.values.frombytes(np.ascontiguousarray(values[order], dtype=float).tobytes())
        self.batch = []

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        """The readings of the batches ended since the last `take`, in log order, no longer held here."""
        out = self.arrays()
        self.stamps, self.values = array("q"), array("d")
        return out

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """All stamps and values, in log order."""
        values = np.frombuffer(self.values, dtype=float)
        return np.frombuffer(self.stamps, dtype=np.int64), values.reshape(-1, self.width) if self.width else values


def _decoder(factory: DecoderFactory, channel: Channel, log: LogFile) -> Callable[[bytes], Any]:
    """The CDR decoder of one of the project's topics, refused by name when the log holds that
    topic in another encoding or without its schema (a foreign file)."""
    schema = log.schemas.get(channel.schema_id)
    decoder = decoder_for(channel, schema, factory)
    if decoder is None:
        encoding = schema.encoding if schema is not None else "no schema"
        raise UserError(
            f"{log.path}: topic {channel.topic} is {channel.message_encoding} ({encoding}); "
            "expected cdr with a ros2msg schema, as docs/log-format.md describes"
        )
    return decoder


def alignment_spread(streams: LogStreams, times_ns: np.ndarray, timing_s: float) -> np.ndarray:
    """How far each value that `synchronise` interpolates may be off (1 sigma, SI units), (T, 10).
    Two parts: the streams' clocks are aligned to within `timing_s` (1 sigma), which at the
    stream's speed s is s * timing_s; and for motion of locally constant acceleration a, linear
    interpolation between readings at t0 and t1 errs by a (t - t0)(t1 - t) / 2, with a taken from
    the change of slope at the bracket's two ends. So a sample at rest is exact, one interpolated
    across a lost burst during a change of speed gets an honest uncertainty instead of a wrong pose.
    Where a neighbouring reading is not finite, the curvature at the bracket's other end stands in."""
    times_ns = np.asarray(times_ns, dtype=np.int64)
    out = np.full((len(times_ns), len(JOINT_NAMES)), np.nan)
    for k, name in enumerate(JOINT_NAMES):
        t, v = streams.joints[name]
        if len(t) >= 2:
            out[:, k] = stream_spread(t, v, times_ns, timing_s, int(t[0]))
    return out


def stream_spread(t: np.ndarray, v: np.ndarray, times_ns: np.ndarray, timing_s: float, origin_ns: int) -> np.ndarray:
    """`alignment_spread` of one stream (at least two readings, in time order) at `times_ns`, its times counted from
    `origin_ns` (its first reading: a stretch of the stream given with its origin gives the whole stream's values)."""
    v = np.where(np.isfinite(v), v, np.nan)  # an infinite reading counts as missing, like NaN
    seconds = (t - origin_ns) * 1e-9
    slope = np.diff(v) / np.maximum(np.diff(seconds), 1e-9)  # of each bracket
    change = np.abs(np.diff(slope)) / np.maximum((seconds[2:] - seconds[:-2]) / 2, 1e-9)  # at each inner reading
    curvature = np.concatenate([[0.0], change, [0.0]])  # per reading; none known at the ends
    after = np.clip(np.searchsorted(t, times_ns, side="right"), 1, len(t) - 1)
    before = after - 1
    a = np.nan_to_num(np.fmax(curvature[before], curvature[after]), nan=0.0)  # a NaN reading: the other end's
    query = (times_ns - origin_ns) * 1e-9
    tau0 = np.clip(query - seconds[before], 0.0, None)
    tau1 = np.clip(seconds[after] - query, 0.0, None)
    speed = np.abs(np.nan_to_num(slope[before], nan=0.0))
    return np.hypot(a * tau0 * tau1 / 2.0, speed * timing_s)


def _sorted(t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Readings in time order, ties in log order; ones already in order are not copied."""
    if np.all(t[1:] >= t[:-1]):
        return t, v
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


def synchronise(streams: LogStreams, times_ns: np.ndarray, max_gap_s: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Configurations q (T, 10) in JOINT_NAMES order at `times_ns`, linearly interpolated, and
    a validity mask: a time is valid only when, for every joint, samples on both sides lie at
    most `max_gap_s` apart (no interpolation across gaps, no extrapolation). Invalid rows hold NaN."""
    times_ns = np.asarray(times_ns, dtype=np.int64)
    q = np.full((len(times_ns), len(JOINT_NAMES)), np.nan)
    valid = np.ones(len(times_ns), dtype=bool)
    for k, name in enumerate(JOINT_NAMES):
        t, v = streams.joints[name]
        if len(t) < 2:
            valid[:] = False
            continue
        q[:, k], bracketed = interpolated(t, v, times_ns, max_gap_s)
        valid &= bracketed
    q[~valid] = np.nan
    return q, valid


def interpolated(t: np.ndarray, v: np.ndarray, times_ns: np.ndarray, max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """One stream (at least two readings, in time order) linearly interpolated at `times_ns`, and where that is
    valid: a reading at the time, or readings on both sides at most `max_gap_s` apart."""
    after = np.searchsorted(t, times_ns, side="right")
    before = np.clip(after - 1, 0, len(t) - 1)
    has_before = after > 0
    exact = has_before & (t[before] == times_ns)
    bracketed = has_before & (after < len(t)) & (t[np.minimum(after, len(t) - 1)] - t[before] <= max_gap_s * 1e9)
    return np.interp(times_ns, t, v), exact | bracketed
