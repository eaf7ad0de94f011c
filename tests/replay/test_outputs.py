"""The estimates MCAP of a replay, read back with mcap-ros2-support's decoder as Foxglove reads it."""

from __future__ import annotations

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from recorder.log_format import POSE_FRAME, TOPIC_ESTIMATED, TOPIC_NETWORK, TOPIC_REFERENCE
from replay.outputs import write_mcap
from tests.conftest import PAPER_YAML
from tests.replay.test_view import NOT_CONVERGED_ROWS, replay_result


def test_every_pose_is_in_one_frame_and_each_estimate_on_its_topic(robot, tmp_path):
    result = replay_result(robot)
    path = write_mcap(tmp_path / "estimates.mcap", result, PAPER_YAML.read_bytes(), {"log": "test"})
    frames: dict[str, set[str]] = {}
    xs: dict[str, list[float]] = {}
    with open(path, "rb") as f:
        for _, channel, _, message in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            frames.setdefault(channel.topic, set()).add(message.header.frame_id)
            xs.setdefault(channel.topic, []).append(message.pose.position.x)
    assert frames == {topic: {POSE_FRAME} for topic in (TOPIC_ESTIMATED, TOPIC_NETWORK, TOPIC_REFERENCE)}
    converged = np.delete(np.arange(len(result)), NOT_CONVERGED_ROWS)
    np.testing.assert_array_equal(xs[TOPIC_ESTIMATED], result.cascade[converged, 0])
    np.testing.assert_array_equal(xs[TOPIC_NETWORK], result.network[:, 0])
    np.testing.assert_array_equal(xs[TOPIC_REFERENCE], result.reference[:, 0])
