"""The reader's fast paths change nothing: an intact log read through its index and decoded by fixed
layout, and a damaged one salvaged, give bit for bit the streams mcap-ros2-support's decoding of the
same messages gives, as the reader did before (every message decoded one by one)."""

from __future__ import annotations

import re

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_ros2.decoder import DecoderFactory

from cablesquad.errors import UserError
from recorder import indexed
from recorder.batch import BATCH
from recorder.indexed import IndexedLog
from recorder.log_format import JOINT_NAMES, TOPIC_JOINTS, TOPIC_REFERENCE, pose_message, stamp_ns
from recorder.mcap_log import LogWriter, run_metadata
from recorder.reader import forward_in_time, open_log_file, read_log
from recorder.salvage import Salvage, salvage
from recorder.simulate import Imperfections
from testkit.fieldlog import write_field_log
from tests.conftest import PAPER_YAML

TOPICS = (TOPIC_JOINTS, TOPIC_REFERENCE)


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    """12 s of a walk with every imperfection of a radio link (losses, bursts, reordering, duplicates)."""
    lossy = Imperfections(loss=0.02, burst=0.002, reorder=0.02, duplicate=0.02)
    return write_field_log(tmp_path_factory.mktemp("fast") / "walk.mcap", PAPER_YAML, 12.0, seed=3, imperfections=lossy)


def reference_streams(decoded) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The streams as the reader made them before: from (topic, mcap-ros2-support message) in log order."""
    readings: dict[str, tuple[list, list]] = {name: ([], []) for name in [*JOINT_NAMES, "reference"]}
    for topic, message in decoded:
        stamp = stamp_ns(message.header.stamp)
        if topic == TOPIC_JOINTS:
            for name, value in zip(message.name, message.position):
                readings[name][0].append(stamp)
                readings[name][1].append(value)
        else:
            pose = message.pose
            readings["reference"][0].append(stamp)
            readings["reference"][1].append(
                [pose.position.x, pose.position.y, 2.0 * np.arctan2(pose.orientation.z, pose.orientation.w)]
            )
    streams = {}
    for name, (times, values) in readings.items():
        t, v = np.array(times, dtype=np.int64), np.array(values, dtype=float)
        keep, _ = forward_in_time(t)
        order = np.argsort(t[keep], kind="stable")
        streams[name] = t[keep][order], v[keep][order]
    return streams


def assert_same(path, expected: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    streams = read_log(path)
    got = {**streams.joints, "reference": (streams.reference_times, streams.reference_poses)}
    for name, (t, v) in expected.items():
        assert len(t) > 0, name
        assert np.array_equal(got[name][0], t), name
        assert got[name][1].tobytes() == v.reshape(got[name][1].shape).tobytes(), name  # bit for bit, NaN included


@pytest.mark.parametrize("batch", [BATCH, 1000])
def test_an_intact_log_is_read_through_its_index_to_the_same_streams(log, batch, monkeypatch):
    """Whether a batch holds every chunk of the log or a few (the readings of one batch are put in log
    order on their own)."""
    monkeypatch.setattr(indexed, "BATCH", batch)
    assert isinstance(open_log_file(log), IndexedLog)
    with open(log, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        decoded = [(c.topic, m) for _, c, _, m in reader.iter_decoded_messages(topics=TOPICS, log_time_order=False)]
    assert_same(log, reference_streams(decoded))


def test_a_log_cut_short_is_salvaged_to_the_same_streams(log, tmp_path):
    with open(log, "rb") as stream:
        chunk = make_reader(stream).get_summary().chunk_indexes[6]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[: chunk.chunk_start_offset + chunk.chunk_length // 2])
    found = salvage(cut)
    assert isinstance(open_log_file(cut), Salvage) and found.damage()
    factory = DecoderFactory()
    channels = {c.id: c for c in found.channels.values() if c.topic in TOPICS}
    decoded = [
        (channels[m.channel_id].topic, factory.decoder_for("cdr", found.schemas[channels[m.channel_id].schema_id])(m.data))
        for m in found.messages
        if m.channel_id in channels
    ]
    with pytest.warns(UserWarning, match="not closed properly"):
        assert_same(cut, reference_streams(decoded))


def test_a_log_without_data_crcs_is_salvaged_since_it_cannot_prove_intact(log, tmp_path):
    """Another tool's log (or an old recover's) without a data section CRC: read as salvage reads it."""
    copy = tmp_path / "no-crc.mcap"
    with open(log, "rb") as source, open(copy, "wb") as out:
        reader = make_reader(source)
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="another tool")
        summary = reader.get_summary()
        schemas = {i: writer.register_schema(s.name, s.encoding, s.data) for i, s in summary.schemas.items()}
        channels = {
            i: writer.register_channel(c.topic, c.message_encoding, schemas[c.schema_id]) for i, c in summary.channels.items()
        }
        for metadata in reader.iter_metadata():
            writer.add_metadata(metadata.name, metadata.metadata)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    assert isinstance(open_log_file(copy), Salvage)
    original = read_log(log)
    again = read_log(copy)
    assert not again.damaged
    for name in JOINT_NAMES:
        assert np.array_equal(again.joints[name][0], original.joints[name][0])
        assert np.array_equal(again.joints[name][1], original.joints[name][1])


def test_a_topic_of_ours_holding_another_type_is_refused_by_name(tmp_path):
    path = tmp_path / "other-type.mcap"
    topics = {TOPIC_JOINTS: "geometry_msgs/msg/PoseStamped"}
    writer = LogWriter(path, PAPER_YAML.read_bytes(), run_metadata(robot_config_hash="x"), 0, topics=topics)
    writer.write(TOPIC_JOINTS, pose_message(1, "tracker", 0.0, 0.0, 0.0), 1, 1)
    writer.close(run_metadata())
    expected = f"{path}: topic {TOPIC_JOINTS} holds geometry_msgs/msg/PoseStamped; expected sensor_msgs/msg/JointState"
    with pytest.raises(UserError, match="^" + re.escape(expected)):
        read_log(path)
