"""The estimates MCAP of a replay, read back with mcap-ros2-support's decoder as Foxglove reads it: the poses, the
frames /tf_static connects them by, and the scene's markers against the robot's kinematics."""

from __future__ import annotations

import dataclasses

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from kinematics.fk import Verdict
from kinematics.robot import Robot
from recorder.cdr import marker_array
from recorder.log_format import (
    POSE_FRAME,
    TOPIC_ESTIMATED,
    TOPIC_NETWORK,
    TOPIC_REFERENCE,
    TOPIC_SCENE,
    TOPIC_TF_STATIC,
    TRACKER_FRAMES,
)
from replay.foxglove_scene import encoded, message, scene
from replay.outputs import write_mcap
from replay.view import ESTIMATE_COLOURS
from tests.conftest import PAPER_YAML
from tests.replay.test_view import NOT_CONVERGED_ROWS, replay_result

POSE_TOPICS = {"reference": TOPIC_REFERENCE, "network": TOPIC_NETWORK, "cascade": TOPIC_ESTIMATED}
LINE_STRIP, LINE_LIST, SPHERE_LIST, ADD, DELETE = 4, 5, 7, 0, 2  # visualization_msgs/Marker constants
GEOMETRY_ATOL = 1e-12  # metres: points computed from the same floats, a few roundings apart
LENGTH_ATOL = 1e-9  # metres: a cable's length from its drawn ends against Robot.inverse, roundings of a square root
COLOUR_ATOL = 1e-7  # std_msgs/ColorRGBA is float32


def read_back(path) -> tuple[dict[str, list], dict[str, str]]:
    """Each topic's decoded messages in file order, and each topic's schema name."""
    messages: dict[str, list] = {}
    schemas: dict[str, str] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _, decoded in reader.iter_decoded_messages(log_time_order=False):
            messages.setdefault(channel.topic, []).append(decoded)
            schemas[channel.topic] = schema.name
    return messages, schemas


def assert_frames_connected(messages: dict[str, list], schemas: dict[str, str]) -> None:
    """/tf_static (the standard type) puts every tracker frame at POSE_FRAME unmoved, and every pose and marker is in a
    frame it connects."""
    assert schemas[TOPIC_TF_STATIC] == "tf2_msgs/msg/TFMessage" and schemas[TOPIC_SCENE] == "visualization_msgs/msg/MarkerArray"
    assert {schemas[topic] for topic in POSE_TOPICS.values() if topic in schemas} == {"geometry_msgs/msg/PoseStamped"}
    (static,) = messages[TOPIC_TF_STATIC]
    assert [(t.header.frame_id, t.child_frame_id) for t in static.transforms] == [(POSE_FRAME, frame) for frame in TRACKER_FRAMES]
    for t in static.transforms:
        moved = t.transform.translation, t.transform.rotation
        assert [(v.x, v.y, v.z) for v in moved] == [(0.0, 0.0, 0.0), (0.0, 0.0, 0.0)] and t.transform.rotation.w == 1.0
    connected = {POSE_FRAME, *TRACKER_FRAMES}
    headers = [m.header for topic in POSE_TOPICS.values() for m in messages.get(topic, [])]
    headers += [marker.header for array in messages[TOPIC_SCENE] for marker in array.markers]
    assert headers and {h.frame_id for h in headers} <= connected


def assert_scene_is_the_kinematics(messages: dict[str, list], robot: Robot, q: np.ndarray, poses: dict[str, np.ndarray]) -> None:
    """One MarkerArray a sample, stamped with it: anchors at Robot.anchors; each stay cable from its base point through
    its anchors to the end of their travel; driving cables from the anchors, as long as Robot.inverse says at the pose
    they are drawn to (the reference, else the cascade) and along the structure matrix's cable directions; each estimate's outline the attachment points B_1..B_4 placed
    at its pose, in its legend colour, deleted where it has no pose; a sample without a finite configuration keeps the
    last stay cables and anchors (sends none) and deletes the driving cables."""
    arrays = messages[TOPIC_SCENE]
    assert len(arrays) == len(q)
    driven = poses.get("reference", poses["cascade"])
    outline = np.vstack([robot.attachments, robot.attachments[:1]])
    stamps = [_ns(m.header.stamp) for m in messages[TOPIC_REFERENCE]] if "reference" in poses else None
    for k, array in enumerate(arrays):
        markers = {m.ns: m for m in array.markers}
        assert len(markers) == len(array.markers) and {m.id for m in array.markers} == {0}
        assert len({_ns(m.header.stamp) for m in array.markers}) == 1
        if stamps is not None:
            assert _ns(array.markers[0].header.stamp) == stamps[k]
        configured = np.isfinite(q[k, 4:]).all()
        if not configured:
            assert "anchors" not in markers and "stay_cables" not in markers
        else:
            anchors = robot.anchors(q[k, 4:][None])[0]
            assert markers["anchors"].type == SPHERE_LIST and markers["anchors"].action == ADD
            np.testing.assert_allclose(_xy(markers["anchors"].points), anchors, atol=GEOMETRY_ATOL)
            _assert_stay_cables(robot, _xy(markers["stay_cables"].points).reshape(2, 2, 2), anchors)
        cables = markers["driving_cables"]
        if not (configured and np.isfinite(driven[k]).all()):
            assert cables.action == DELETE
        else:
            ends = _xy(cables.points).reshape(4, 2, 2)
            assert cables.type == LINE_LIST and cables.action == ADD
            np.testing.assert_allclose(ends[:, 0], anchors, atol=GEOMETRY_ATOL)
            lengths = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1)
            np.testing.assert_allclose(lengths, robot.inverse(driven[k][None], q[k, 4:])[0], atol=LENGTH_ATOL)
            directions = robot.structure_matrix(driven[k][None], q[k, 4:])[0, :2].T  # unit, platform to anchor
            np.testing.assert_allclose((ends[:, 0] - ends[:, 1]) / lengths[:, None], directions, atol=LENGTH_ATOL)
        for name, estimate in poses.items():
            marker = markers[name]
            if not np.isfinite(estimate[k]).all():
                assert marker.action == DELETE
                continue
            assert marker.type == LINE_STRIP and marker.action == ADD
            np.testing.assert_array_equal(_xy(marker.points), outline)
            p, o = marker.pose.position, marker.pose.orientation
            placed = [p.x, p.y, p.z, o.x, o.y, o.z, o.w]
            phi = estimate[k, 2]
            np.testing.assert_allclose(placed, [*estimate[k, :2], 0, 0, 0, np.sin(phi / 2), np.cos(phi / 2)], atol=GEOMETRY_ATOL)
            colour = [marker.color.r, marker.color.g, marker.color.b, marker.color.a]
            np.testing.assert_allclose(colour, [*np.divide(ESTIMATE_COLOURS[name], 255), 1.0], atol=COLOUR_ATOL)


def _assert_stay_cables(robot: Robot, strips: np.ndarray, anchors: np.ndarray) -> None:
    """Each stay cable (alpha, beta) starts at its base point, is as long as the anchors' travel, and its anchors lie on
    it."""
    for column, (start, end) in enumerate(strips):
        riders = robot.angle_column == column
        np.testing.assert_allclose(start, robot.base[riders][0], atol=GEOMETRY_ATOL)
        along = end - start
        np.testing.assert_allclose(np.linalg.norm(along), robot.u_limits[1], atol=GEOMETRY_ATOL)
        offsets = anchors[riders] - start
        across = along[0] * offsets[:, 1] - along[1] * offsets[:, 0]
        np.testing.assert_allclose(across / np.linalg.norm(along), 0.0, atol=GEOMETRY_ATOL)
        assert np.all(offsets @ along >= -GEOMETRY_ATOL)


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def _xy(points) -> np.ndarray:
    """geometry_msgs/Point[] as (k, 2), z asserted 0 (the plane of {g})."""
    assert all(p.z == 0.0 for p in points)
    return np.array([[p.x, p.y] for p in points]).reshape(-1, 2)


def estimates_of(result) -> dict[str, np.ndarray]:
    """Each estimate's poses as the replay reports them, NaN where it has none."""
    converged = np.asarray(result.verdict) == Verdict.CONVERGED
    poses = {"network": result.network, "cascade": np.where(converged[:, None], result.cascade, np.nan)}
    return poses | ({"reference": result.reference} if result.reference is not None else {})


def test_every_pose_is_in_one_frame_and_each_estimate_on_its_topic(robot, tmp_path):
    result = replay_result(robot)
    path = write_mcap(tmp_path / "estimates.mcap", robot, result, PAPER_YAML.read_bytes(), {"log": "test"})
    messages, schemas = read_back(path)
    assert sorted(messages) == sorted([*POSE_TOPICS.values(), TOPIC_TF_STATIC, TOPIC_SCENE])
    assert {m.header.frame_id for topic in POSE_TOPICS.values() for m in messages[topic]} == {POSE_FRAME}
    converged = np.delete(np.arange(len(result)), NOT_CONVERGED_ROWS)
    xs = {topic: [m.pose.position.x for m in messages[topic]] for topic in POSE_TOPICS.values()}
    np.testing.assert_array_equal(xs[TOPIC_ESTIMATED], result.cascade[converged, 0])
    np.testing.assert_array_equal(xs[TOPIC_NETWORK], result.network[:, 0])
    np.testing.assert_array_equal(xs[TOPIC_REFERENCE], result.reference[:, 0])
    phi = [2 * np.arctan2(m.pose.orientation.z, m.pose.orientation.w) for m in messages[TOPIC_REFERENCE]]
    np.testing.assert_allclose(phi, result.reference[:, 2], atol=1e-15)
    assert_frames_connected(messages, schemas)


def test_the_scene_is_the_robot_geometry_at_each_estimate(robot, tmp_path):
    """The published trajectory, the cascade withheld on NOT_CONVERGED_ROWS; there its outline is deleted."""
    result = replay_result(robot)
    path = write_mcap(tmp_path / "estimates.mcap", robot, result, PAPER_YAML.read_bytes(), {"log": "test"})
    messages, _ = read_back(path)
    assert_scene_is_the_kinematics(messages, robot, result.q, estimates_of(result))
    withheld = [{m.ns: m.action for m in messages[TOPIC_SCENE][k].markers}["cascade"] for k in NOT_CONVERGED_ROWS]
    assert withheld == [DELETE] * len(NOT_CONVERGED_ROWS)
    cables = next(m for m in messages[TOPIC_SCENE][0].markers if m.ns == "driving_cables")
    lengths = np.linalg.norm(np.diff(_xy(cables.points).reshape(4, 2, 2), axis=1), axis=2).ravel()
    np.testing.assert_allclose(lengths, result.q[0, :4], atol=LENGTH_ATOL)  # the lengths the reference was simulated with


def test_without_a_reference_or_a_configuration_the_scene_keeps_what_it_knows(robot, tmp_path):
    """No tracker: the driving cables go to the cascade's pose (deleted where it has none); a sample whose
    configuration is not finite sends no stay cables or anchors (Foxglove keeps the last) and deletes the cables."""
    result = replay_result(robot, with_reference=False)
    q = result.q.copy()
    q[[3, 4], 6] = np.nan
    network = result.network.copy()
    network[3] = np.nan
    result = dataclasses.replace(result, q=q, network=network)
    path = write_mcap(tmp_path / "estimates.mcap", robot, result, PAPER_YAML.read_bytes(), {"log": "test"})
    messages, schemas = read_back(path)
    assert TOPIC_REFERENCE not in messages and len(messages[TOPIC_NETWORK]) == len(result) - 1
    assert_frames_connected(messages, schemas)
    assert_scene_is_the_kinematics(messages, robot, q, estimates_of(result))
    assert [len(messages[TOPIC_SCENE][k].markers) for k in (2, 3)] == [5, 3]  # stays, anchors, cables, network, cascade


def test_the_scene_written_as_columns_is_what_the_message_encoder_writes(robot):
    """Samples of every layout (an outline deleted, a configuration unknown, a pose unknown) encoded a layout at a
    time equal, byte for byte, each sample's message through recorder/cdr.py's encoder."""
    result = replay_result(robot)
    q, network = result.q.copy(), result.network.copy()
    q[[3, 4], 6] = np.nan
    network[[4, 30]] = np.nan
    view = scene(robot, dataclasses.replace(result, q=q, network=network))
    written = encoded(view)
    assert len({len(data) for data in written}) >= 4
    assert written == [marker_array(message(view, k)) for k in range(len(result))]
