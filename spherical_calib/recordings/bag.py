"""``import-bag``: a ROS bag to a DATASET (SPEC §10), with the ``rosbags`` library (no ROS).

A ROS 1 ``.bag`` file or a ROS 2 bag folder (sqlite3 or MCAP storage) is opened with
``rosbags.highlevel.AnyReader`` (message definitions from the bag, else the latest ROS 2 type
store). The image topic holds ``sensor_msgs/msg/Image`` (``mono8``, ``bgr8``, ``rgb8``) or
``sensor_msgs/msg/CompressedImage``; the joints come from ``sensor_msgs/msg/JointState``,
matched by name to the mechanism's joints (``--joint-names a=q1,b=q5`` maps the bag's names),
or, for a known-poses mechanism, from ``geometry_msgs/msg/PoseStamped`` or
``geometry_msgs/msg/TransformStamped`` (base to platform). Every time is a header stamp, in
seconds from the first joint reading's.

The readings are read first (small); the images are streamed twice by
:func:`~spherical_calib.recordings.importer.import_recording`: once to measure their change,
once to decode only the chosen frames. A bag that cannot be read, or is cut short, is bad
input (exit status 2) and leaves no DATASET.
"""

from __future__ import annotations

import os
import sqlite3
import struct
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

from spherical_calib.exceptions import InputError
from spherical_calib.kinematics.mechanism import Mechanism
from spherical_calib.recordings.importer import (
    ImportOptions,
    ImportResult,
    check_import_output,
    import_recording,
)
from spherical_calib.recordings.still import JointStream, quaternion_column

#: What to install for this command.
EXTRA_HINT = (
    "import-bag needs the rosbags library, an optional dependency: "
    "pip install 'spherical_calib[bags]'"
)
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
JOINT_STATE = "sensor_msgs/msg/JointState"
POSE = "geometry_msgs/msg/PoseStamped"
TRANSFORM = "geometry_msgs/msg/TransformStamped"


def rosbags_available() -> bool:
    """Whether the optional ``rosbags`` library is installed."""
    try:
        import rosbags.highlevel  # noqa: F401
    except ImportError:
        return False
    return True


def _reader_errors() -> tuple[type[BaseException], ...]:
    """What the readers raise on a damaged or truncated bag."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2
    from rosbags.serde import SerdeError

    return (
        AnyReaderError,
        ReaderError1,
        ReaderError2,
        SerdeError,
        sqlite3.DatabaseError,
        struct.error,
        EOFError,
    )


def parse_joint_names(text: str | None, mechanism: Mechanism) -> dict[str, str]:
    """``--joint-names a=q1,b=q5``: {bag name: mechanism joint}; each joint not mapped keeps
    its own name.

    Raises:
        InputError: a malformed item, or a target that is not one of the mechanism's joints.
    """
    names = tuple(mechanism.joint_names)
    mapping: dict[str, str] = {}
    for item in (text or "").split(","):
        if not item.strip():
            continue
        bag, sep, mine = (s.strip() for s in item.partition("="))
        if not sep or not bag or not mine:
            raise InputError(f"--joint-names: {item!r} is not BAG_NAME=JOINT")
        if mine not in names:
            raise InputError(
                f"--joint-names: {mine!r} is not a joint of the mechanism ({', '.join(names)})"
            )
        mapping[bag] = mine
    mapped = set(mapping.values())
    for n in names:
        if n not in mapped:
            mapping.setdefault(n, n)
    return mapping


def import_bag(
    bag: str | os.PathLike,
    root: str | os.PathLike,
    *,
    camera,
    target,
    mechanism: Mechanism,
    image_topic: str,
    joints_topic: str | None = None,
    pose_topic: str | None = None,
    joint_names: Mapping[str, str] | None = None,
    options: ImportOptions | None = None,
    camera_file: str | os.PathLike | None = None,
    target_file: str | os.PathLike | None = None,
    progress: bool = True,
) -> ImportResult:
    """A DATASET from a ROS bag (module docstring).

    Args:
        bag: A ROS 1 ``.bag`` file or a ROS 2 bag folder.
        root: The DATASET folder to create.
        image_topic: The pictures' topic.
        joints_topic: The JointState topic (five-bar and serial chains).
        pose_topic: The platform pose topic (known-poses mechanisms).
        joint_names: {name in the bag: mechanism joint} (:func:`parse_joint_names`).
        The rest: as :func:`~spherical_calib.recordings.importer.import_recording`.

    Raises:
        InputError: no rosbags library, a missing or unreadable bag, a topic that is not in it
            or of the wrong type, joint names that do not match, and the import's own errors.
    """
    if not rosbags_available():
        raise InputError(EXTRA_HINT)
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = Path(bag)
    known = mechanism.kind == "known-poses"
    if known and (pose_topic is None or joints_topic is not None):
        raise InputError("a known-poses mechanism takes its platform poses from --pose-topic")
    if not known and (joints_topic is None or pose_topic is not None):
        raise InputError(f"a {mechanism.kind} mechanism takes its joints from --joints-topic")
    if not path.exists():
        raise InputError("bag not found", str(path))
    if (
        path.is_file()
        and path.suffix in (".db3", ".mcap")
        and (path.parent / "metadata.yaml").is_file()
    ):
        path = path.parent  # a ROS 2 bag's storage file: the bag is its folder
    check_import_output(root)
    errors = _reader_errors()
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.LATEST)) as reader:
            image_conns, image_type = _topic(
                reader, image_topic, (IMAGE, COMPRESSED), "--image-topic"
            )
            if known:
                conns, kind = _topic(reader, pose_topic, (POSE, TRANSFORM), "--pose-topic")
                t_ns, q = _read_poses(reader, conns, kind, pose_topic)
                source_topic = pose_topic
            else:
                conns, _ = _topic(reader, joints_topic, (JOINT_STATE,), "--joints-topic")
                mapping = dict(joint_names or parse_joint_names(None, mechanism))
                t_ns, q = _read_joint_states(reader, conns, joints_topic, mechanism, mapping)
                source_topic = joints_topic
            order = np.argsort(t_ns, kind="stable")
            t0 = int(t_ns[order[0]])
            stream = JointStream(
                (t_ns[order] - t0) * 1e-9,
                q[order],
                tuple(mechanism.joint_names),
                quaternion_column(tuple(mechanism.joint_names)),
                f"{path}, topic {source_topic}",
            )
            frames = _BagFrames(reader, image_conns, image_type, t0, image_topic)
            source = {
                "bag": str(path),
                "image_topic": image_topic,
                "image_type": image_type,
                "joints_topic": joints_topic,
                "pose_topic": pose_topic,
                "time_origin_ns": t0,
            }
            return import_recording(
                frames,
                stream,
                root,
                camera=camera,
                target=target,
                mechanism=mechanism,
                options=options,
                camera_file=camera_file,
                target_file=target_file,
                source=source,
                progress=progress,
            )
    except errors as exc:
        detail = str(exc).strip() or type(exc).__name__
        raise InputError(
            f"cannot read the bag (damaged or truncated?): {detail}", str(path)
        ) from None


def _topic(reader, topic: str, types: tuple[str, ...], option: str):
    """(connections, message type) of a topic, which must be of one of ``types``."""
    topics = reader.topics
    if topic not in topics:
        fitting = sorted(n for n, info in topics.items() if info.msgtype in types)
        hint = f"; topics of that type: {', '.join(fitting)}" if fitting else ""
        raise InputError(f"{option} {topic}: no such topic in the bag{hint}", str(reader.paths[0]))
    info = topics[topic]
    if info.msgtype not in types:
        raise InputError(
            f"{option} {topic} holds {info.msgtype}, expected {' or '.join(types)}",
            str(reader.paths[0]),
        )
    if not info.msgcount:
        raise InputError(f"{option} {topic} has no messages", str(reader.paths[0]))
    return info.connections, info.msgtype


def _stamp_ns(msg, topic: str, k: int, where: str) -> int:
    """The header stamp, ns; a zero stamp (a publisher that did not fill the header) is bad
    input: the times must be the messages' (SPEC §10)."""
    s = msg.header.stamp
    ns = int(s.sec) * 1_000_000_000 + int(s.nanosec)
    if ns == 0:
        raise InputError(
            f"topic {topic}, message {k + 1}: the header stamp is 0 (its publisher "
            f"did not fill it in); the import needs the messages' own times",
            where,
        )
    return ns


def _read_joint_states(
    reader, conns, topic: str, mechanism: Mechanism, mapping: Mapping[str, str]
) -> tuple[np.ndarray, np.ndarray]:
    names = tuple(mechanism.joint_names)
    where = str(reader.paths[0])
    columns: dict[tuple[str, ...], np.ndarray] = {}
    stamps, rows = [], []
    for k, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
        msg = reader.deserialize(raw, conn.msgtype)
        key = tuple(msg.name)
        idx = columns.get(key)
        if idx is None:
            mine = {mapping[n]: i for i, n in enumerate(key) if n in mapping}
            missing = [n for n in names if n not in mine]
            if missing:
                bag_names = [b for b, m in mapping.items() if m in missing]
                raise InputError(
                    f"topic {topic}, message {k + 1}: its joints are named "
                    f"{', '.join(key) or '(none)'}, none is {' or '.join(bag_names)} (for "
                    f"{', '.join(missing)}); map the names with --joint-names "
                    f"NAME={missing[0]},...",
                    where,
                )
            idx = columns[key] = np.array([mine[n] for n in names])
        position = np.asarray(msg.position, float)
        if position.size != len(key) or not np.all(np.isfinite(position[idx])):
            raise InputError(
                f"topic {topic}, message {k + 1}: {position.size} positions for "
                f"{len(key)} names, or not finite",
                where,
            )
        stamps.append(_stamp_ns(msg, topic, k, where))
        rows.append(position[idx])
    return np.array(stamps, dtype=np.int64), np.array(rows, float).reshape(-1, len(names))


def _read_poses(reader, conns, kind: str, topic: str) -> tuple[np.ndarray, np.ndarray]:
    stamps, rows = [], []
    for k, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
        msg = reader.deserialize(raw, conn.msgtype)
        if kind == POSE:
            p, r = msg.pose.position, msg.pose.orientation
        else:
            p, r = msg.transform.translation, msg.transform.rotation
        row = np.array([p.x, p.y, p.z, r.w, r.x, r.y, r.z], float)
        norm = np.linalg.norm(row[3:])
        if not np.all(np.isfinite(row)) or abs(norm - 1.0) > 1e-3:
            raise InputError(
                f"topic {topic}, message {k + 1}: not a pose with a unit "
                f"quaternion ({row.tolist()})",
                str(reader.paths[0]),
            )
        row[3:] /= norm
        stamps.append(_stamp_ns(msg, topic, k, str(reader.paths[0])))
        rows.append(row)
    return np.array(stamps, dtype=np.int64), np.array(rows, float).reshape(-1, 7)


class _BagFrames:
    """The image topic as a :class:`~spherical_calib.recordings.importer.FrameSource`."""

    def __init__(self, reader, conns, msgtype: str, t0_ns: int, topic: str) -> None:
        self.reader = reader
        self.topic = topic
        self.where = str(reader.paths[0])
        description = f"{self.where}, topic {topic}"
        self.conns = conns
        self.msgtype = msgtype
        self.t0_ns = t0_ns
        self.description = description
        self.n_frames = sum(c.msgcount for c in conns) or None

    def _messages(self) -> Iterator[tuple[int, object]]:
        for k, (conn, _, raw) in enumerate(self.reader.messages(connections=self.conns)):
            yield k, (conn, raw)

    def _decode(self, k: int, msg) -> np.ndarray:
        from spherical_calib.vision.frames import gray_from_encoded, gray_from_raw

        try:
            if self.msgtype == IMAGE:
                return gray_from_raw(
                    msg.encoding, int(msg.width), int(msg.height), int(msg.step), msg.data
                )
            return gray_from_encoded(msg.data)
        except ValueError as exc:
            raise InputError(f"image message {k + 1}: {exc}", self.description) from None

    def scan(self) -> Iterator[tuple[float, np.ndarray]]:
        for k, (conn, raw) in self._messages():
            msg = self.reader.deserialize(raw, conn.msgtype)
            stamp = _stamp_ns(msg, self.topic, k, self.where)
            yield (stamp - self.t0_ns) * 1e-9, self._decode(k, msg)

    def fetch(self, wanted: set[int]) -> Iterator[tuple[int, np.ndarray]]:
        last = max(wanted, default=-1)
        for k, (conn, raw) in self._messages():
            if k > last:
                return
            if k in wanted:
                yield k, self._decode(k, self.reader.deserialize(raw, conn.msgtype))
