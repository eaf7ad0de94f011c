"""The log reader other packages use: a log's configuration and reference-pose streams as
arrays, and their synchronisation onto a common timeline without inventing samples."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from mcap_ros2.decoder import DecoderFactory

from cablesquad.errors import UserError
from recorder.ingest import CLOCK_JUMP_NS
from recorder.log_format import ATTACHMENT_ROBOT, JOINT_NAMES, METADATA_RUN, TOPIC_JOINTS, TOPIC_RAW, TOPIC_REFERENCE, stamp_ns
from recorder.salvage import Salvage, salvage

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
    """Open a log; a damaged one is read as far as it is intact, with a DamagedLogWarning."""
    path = Path(path)
    found = salvage(path)
    damage = found.damage()
    if damage:
        warnings.warn(f"{path}: {'; '.join(damage)}; {len(found.messages)} messages read", DamagedLogWarning, stacklevel=2)
    run = next((m.metadata for m in found.metadata if m.name == METADATA_RUN), None)
    if not run or "robot_config_hash" not in run:
        raise UserError(
            f"{path}: no run metadata naming its robot config (not a log written by `recorder record`, or damaged "
            "before its metadata; docs/log-format.md)"
        )
    decoded = decode_topics(found, (TOPIC_JOINTS, TOPIC_REFERENCE))
    joints: dict[str, tuple[list[int], list[float]]] = {name: ([], []) for name in JOINT_NAMES}
    for message in decoded.get(TOPIC_JOINTS, []):
        stamp = stamp_ns(message.header.stamp)
        for name, value in zip(message.name, message.position):
            if name in joints:
                joints[name][0].append(stamp)
                joints[name][1].append(value)
    reference = decoded.get(TOPIC_REFERENCE, [])
    ref_t = np.array([stamp_ns(m.header.stamp) for m in reference], dtype=np.int64)
    ref_pose = np.array(
        [[m.pose.position.x, m.pose.position.y, 2.0 * np.arctan2(m.pose.orientation.z, m.pose.orientation.w)] for m in reference]
    ).reshape(-1, 3)
    robot_yaml = next((a.data for a in found.attachments if a.name == ATTACHMENT_ROBOT), b"")
    backwards: dict[str, tuple[int, float]] = {}
    streams: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    stamped: list[tuple[str, tuple[npt.ArrayLike, npt.ArrayLike]]] = [*joints.items(), ("reference", (ref_t, ref_pose))]
    for name, (times, values) in stamped:
        t = np.array(times, dtype=np.int64)
        keep, step = forward_in_time(t)
        if not keep.all():
            backwards[name] = (int((~keep).sum()), step)
        streams[name] = _sorted(t[keep], np.asarray(values, dtype=float)[keep])
    ref_t, ref_pose = streams.pop("reference")
    return LogStreams(path, dict(run), robot_yaml, streams, ref_t, ref_pose.reshape(-1, 3), bool(damage), backwards)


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


def read_log_noting_damage(path: str | Path) -> tuple[LogStreams, list[str]]:
    """`read_log`, with the damage warnings returned as messages for the caller to report."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DamagedLogWarning)
        streams = read_log(path)
    return streams, [str(w.message) for w in caught if issubclass(w.category, DamagedLogWarning)]


def raw_frames(path: str | Path) -> list[tuple[int, bytes]]:
    """Every frame kept as received: (receive time ns, bytes), in log order."""
    messages = decode_topics(salvage(Path(path)), (TOPIC_RAW,)).get(TOPIC_RAW, [])
    return [(stamp_ns(m.receive_stamp), bytes(m.data)) for m in messages]


def decode_topics(found: Salvage, topics: tuple[str, ...]) -> dict[str, list]:
    """Decoded ROS 2 messages of the given topics, per topic, in log order."""
    factory = DecoderFactory()
    decoders: dict[int, Callable[[bytes], Any]] = {}
    out: dict[str, list] = {}
    for message in found.messages:
        channel = found.channels.get(message.channel_id)
        if channel is None or channel.topic not in topics:
            continue
        if channel.id not in decoders:
            decoders[channel.id] = _decoder(factory, channel, found)
        out.setdefault(channel.topic, []).append(decoders[channel.id](message.data))
    return out


def _decoder(factory: DecoderFactory, channel: Any, found: Salvage) -> Callable[[bytes], Any]:
    """The CDR decoder of one of the project's topics, refused by name when the log holds that
    topic in another encoding or without its schema (a foreign file)."""
    schema = found.schemas.get(channel.schema_id)
    decoder = factory.decoder_for(channel.message_encoding, schema) if schema is not None else None
    if decoder is None:
        encoding = schema.encoding if schema is not None else "no schema"
        raise UserError(
            f"{found.path}: topic {channel.topic} is {channel.message_encoding} ({encoding}); "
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
        if len(t) < 2:
            continue
        v = np.where(np.isfinite(v), v, np.nan)  # an infinite reading counts as missing, like NaN
        seconds = (t - t[0]) * 1e-9
        slope = np.diff(v) / np.maximum(np.diff(seconds), 1e-9)  # of each bracket
        change = np.abs(np.diff(slope)) / np.maximum((seconds[2:] - seconds[:-2]) / 2, 1e-9)  # at each inner reading
        curvature = np.concatenate([[0.0], change, [0.0]])  # per reading; none known at the ends
        after = np.clip(np.searchsorted(t, times_ns, side="right"), 1, len(t) - 1)
        before = after - 1
        a = np.nan_to_num(np.fmax(curvature[before], curvature[after]), nan=0.0)  # a NaN reading: the other end's
        query = (times_ns - t[0]) * 1e-9
        tau0 = np.clip(query - seconds[before], 0.0, None)
        tau1 = np.clip(seconds[after] - query, 0.0, None)
        speed = np.abs(np.nan_to_num(slope[before], nan=0.0))
        out[:, k] = np.hypot(a * tau0 * tau1 / 2.0, speed * timing_s)
    return out


def _sorted(t: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


def synchronise(streams: LogStreams, times_ns: np.ndarray, max_gap_s: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Configurations q (T, 10) in JOINT_NAMES order at `times_ns`, linearly interpolated, and
    a validity mask: a time is valid only when, for every joint, samples on both sides lie at
    most `max_gap_s` apart (no interpolation across gaps, no extrapolation). Invalid rows hold NaN."""
    times_ns = np.asarray(times_ns, dtype=np.int64)
    q = np.full((len(times_ns), len(JOINT_NAMES)), np.nan)
    valid = np.ones(len(times_ns), dtype=bool)
    gap_ns = max_gap_s * 1e9
    for k, name in enumerate(JOINT_NAMES):
        t, v = streams.joints[name]
        if len(t) < 2:
            valid[:] = False
            continue
        after = np.searchsorted(t, times_ns, side="right")
        before = np.clip(after - 1, 0, len(t) - 1)
        has_before = after > 0
        exact = has_before & (t[before] == times_ns)
        bracketed = has_before & (after < len(t)) & (t[np.minimum(after, len(t) - 1)] - t[before] <= gap_ns)
        valid &= exact | bracketed
        q[:, k] = np.interp(times_ns, t, v)
    q[~valid] = np.nan
    return q, valid
