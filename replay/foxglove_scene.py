"""The replay's scene for Foxglove: per sample one visualization_msgs/MarkerArray in POSE_FRAME, so a 3D panel shows
the squad as the Rerun view does, without configuration.

Namespaces: `stay_cables` (LINE_LIST from each stay cable's base point to the end of the anchors' travel), `anchors`
(SPHERE_LIST of A_1..A_4), `driving_cables` (LINE_LIST from each anchor to its attachment point on the platform at the
reference pose, else the cascade's), and one LINE_STRIP per estimate (`reference`, `network`, `cascade`): the outline
through B_1..B_4 in the platform frame, placed by the marker's pose, which is the estimate's own. A sample whose
configuration is not finite sends no stay cables or anchors, so Foxglove keeps the last ones; a pose that is unknown
(the cascade did not converge, the network had no input) deletes its marker, so a stale pose never reads as current.
All geometry is kinematics' (Robot.anchors, Robot.cable_vectors); the estimates' colours are the Rerun view's legend.

The messages are written as columns (recorder/cdr.py `encode_columns`): samples that draw the same markers share one
layout, whose template is encoded once and takes each sample's stamps, points and poses as arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinematics.fk import Verdict
from kinematics.robot import Robot
from recorder.cdr import Layout, encode_columns, layout
from recorder.log_format import POSE_FRAME, pose_floats, stamp
from recorder.rerun_scene import ANCHOR_COLOUR, CABLE_COLOUR, ESTIMATE_COLOURS, STAY_COLOUR
from replay.results import ReplayResult

SCHEMA = "visualization_msgs/msg/MarkerArray"
LINE_STRIP, LINE_LIST, SPHERE_LIST = 4, 5, 7  # visualization_msgs/Marker types
ADD, DELETE = 0, 2
CONTEXT_COLOURS = {"stay_cables": STAY_COLOUR, "anchors": ANCHOR_COLOUR, "driving_cables": CABLE_COLOUR}  # the Rerun view's
WIDTHS = {  # line widths and sphere diameters, in platform radii: the reference widest, under the estimates
    "stay_cables": 0.05,
    "anchors": 0.25,
    "driving_cables": 0.02,
    "reference": 0.1,
    "network": 0.03,
    "cascade": 0.03,
}
POSE_FLOATS, SCALE_FLOATS = 7, 3  # a marker's float64s: pose, scale, then its points' x, y, z
STAMPS = 3  # a marker's stamps: header, lifetime, texture header
UNMOVED = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
_UNUSED = {  # the Marker fields the scene leaves empty
    "lifetime": {"sec": 0, "nanosec": 0},
    "frame_locked": False,
    "colors": [],
    "texture_resource": "",
    "texture": {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": ""}, "format": "", "data": b""},
    "uv_coordinates": [],
    "text": "",
    "mesh_resource": "",
    "mesh_file": {"filename": "", "data": b""},
    "mesh_use_embedded_materials": False,
}


@dataclass(frozen=True)
class Scene:
    """What each sample draws, in {g}: `lines` per context namespace (N, k, 2), NaN where unknown; the estimates'
    poses (N, 3), NaN where there is none; the platform outline in its own frame (5, 2)."""

    time_ns: np.ndarray
    lines: dict[str, np.ndarray]
    poses: dict[str, np.ndarray]
    outline: np.ndarray
    platform_radius: float


def scene(robot: Robot, result: ReplayResult) -> Scene:
    """The scene of a replay: stay cables, anchors and driving cables from kinematics, and the estimates' poses."""
    configs = np.asarray(result.q, dtype=float)[:, 4:]
    known = np.all(np.isfinite(configs), axis=1)
    n = len(configs)
    anchors, stays, attached = np.full((n, 4, 2), np.nan), np.full((n, 4, 2), np.nan), np.full((n, 4, 2), np.nan)
    if known.any():
        rows = configs[known]
        anchors[known] = robot.anchors(rows)
        travel = rows.copy()
        travel[:, :4] = robot.u_limits[1]
        riders = [int(np.argmax(robot.angle_column == column)) for column in (0, 1)]  # one anchor per stay cable
        ends = robot.anchors(travel)[:, riders]
        stays[known] = np.stack([np.broadcast_to(robot.base[riders], ends.shape), ends], axis=2).reshape(-1, 4, 2)
        ax, ay = robot.anchor_xy(rows)
        vx, vy, _, _ = robot.cable_vectors(_driven(result)[known].T, (ax, ay))
        attached[known] = np.stack([(ax - vx).T, (ay - vy).T], axis=-1)  # A_i - v_i = p + R(phi) B_i
    cables = np.stack([anchors, attached], axis=2).reshape(n, 8, 2)
    return Scene(
        np.asarray(result.time_ns, dtype=np.int64),
        {"stay_cables": stays, "anchors": anchors, "driving_cables": cables},
        _estimates(result),
        np.vstack([robot.attachments, robot.attachments[:1]]),
        robot.platform_radius,
    )


def encoded(view: Scene) -> list[bytes]:
    """Each sample's MarkerArray in CDR, in time order: the samples of each layout (which markers are drawn, which
    deleted) written at once from one template."""
    drawn = _drawn(view)
    out: list[bytes] = [b""] * len(view.time_ns)
    shapes = drawn @ (1 << np.arange(drawn.shape[1]))
    for shape in np.unique(shapes).tolist():
        rows = np.flatnonzero(shapes == shape)
        first = message(view, int(rows[0]))
        template = layout(SCHEMA, first)
        floats = np.tile(_template_floats(template), (len(rows), 1))
        stamps = np.zeros((len(rows), len(template.stamps)), dtype=np.int64)
        at = 0
        for k, marker in enumerate(first["markers"]):
            stamps[:, k * STAMPS] = view.time_ns[rows]
            points = len(marker["points"])
            if marker["ns"] in view.lines and points:
                floats[:, at + POSE_FLOATS + SCALE_FLOATS : at + POSE_FLOATS + SCALE_FLOATS + 3 * points] = _xyz(
                    view.lines[marker["ns"]][rows]
                )
            elif marker["ns"] in view.poses and points:
                floats[:, at : at + POSE_FLOATS] = pose_floats(view.poses[marker["ns"]][rows])
            at += POSE_FLOATS + SCALE_FLOATS + 3 * points
        for row, data in zip(rows.tolist(), encode_columns(template, stamps, floats)):
            out[row] = data
    return out


def _template_floats(template: Layout) -> np.ndarray:
    """The float64s of a layout's template, in the order written."""
    data = np.frombuffer(template.template, dtype=np.uint8)
    return data[template.floats[:, None] + np.arange(8)].copy().view("<f8").ravel()


def message(view: Scene, k: int) -> dict:
    """Sample k's MarkerArray as a message dict (recorder/cdr.py encodes it)."""
    header = {"stamp": stamp(int(view.time_ns[k])), "frame_id": POSE_FRAME}
    markers = []
    for ns, points in view.lines.items():
        if np.isfinite(points[k]).all():
            markers.append(_marker(header, ns, SPHERE_LIST if ns == "anchors" else LINE_LIST, view, points[k]))
        elif ns == "driving_cables":
            markers.append(_marker(header, ns, LINE_LIST, view, None))
    for ns, poses in view.poses.items():
        pose = poses[k] if np.isfinite(poses[k]).all() else None
        markers.append(_marker(header, ns, LINE_STRIP, view, None if pose is None else view.outline, pose))
    return {"markers": markers}


def _drawn(view: Scene) -> np.ndarray:
    """Per sample which context lines and which poses are known (N, namespaces): the sample's layout."""
    known = [np.isfinite(points).all(axis=(1, 2)) for points in view.lines.values()]
    known += [np.isfinite(poses).all(axis=1) for poses in view.poses.values()]
    return np.column_stack(known)


def _xyz(points: np.ndarray) -> np.ndarray:
    """Points (n, k, 2) as rows of x, y, 0 (n, 3k)."""
    return np.concatenate([points, np.zeros((*points.shape[:2], 1))], axis=2).reshape(len(points), -1)


def _driven(result: ReplayResult) -> np.ndarray:
    """The poses the driving cables are drawn to: the reference's where there is one, else the cascade's."""
    return np.asarray(result.reference if result.reference is not None else result.cascade, dtype=float)


def _estimates(result: ReplayResult) -> dict[str, np.ndarray]:
    """The poses of each estimate drawn, NaN where it has none: reference (if any), network, cascade (converged only)."""
    converged = np.asarray(result.verdict) == Verdict.CONVERGED
    out = {} if result.reference is None else {"reference": np.asarray(result.reference, dtype=float)}
    out["network"] = np.asarray(result.network, dtype=float)
    out["cascade"] = np.where(converged[:, None], np.asarray(result.cascade, dtype=float), np.nan)
    return out


def _marker(header: dict, ns: str, kind: int, view: Scene, points: np.ndarray | None, pose: np.ndarray | None = None) -> dict:
    """A marker of `points` (k, 2) at z = 0, placed at `pose` (x, y, phi) or unmoved; deleted where `points` is None."""
    width = WIDTHS[ns] * view.platform_radius
    r, g, b = ESTIMATE_COLOURS.get(ns) or CONTEXT_COLOURS[ns]
    x, y, z, qx, qy, qz, qw = UNMOVED.tolist() if pose is None else pose_floats(pose[None])[0].tolist()
    return {
        "header": header,
        "ns": ns,
        "id": 0,
        "type": kind,
        "action": DELETE if points is None else ADD,
        "pose": {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}},
        "scale": {"x": width, "y": width, "z": width},
        "color": {"r": r / 255, "g": g / 255, "b": b / 255, "a": 1.0},
        "points": [] if points is None else [{"x": x, "y": y, "z": 0.0} for x, y in points.tolist()],
        **_UNUSED,
    }
