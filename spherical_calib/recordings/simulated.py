"""Simulated recordings: a device stepping through stops, filmed, with its joint stream; and
writers that put one into a ROS bag (``rosbags``) or a video with a joint log.

The device stands at each stop for about ``still_s`` and moves to the next over about
``move_s`` with a cosine profile (accelerating as it decelerates); each duration is drawn
uniformly within 25% of its nominal value, so that the motions fall at every phase of the
frame clock (as a real recording's do). Its true joints at stop k are the command plus
the positioning error; the joints are read at ``joint_hz`` with the encoder's noise; the camera
exposes a frame for ``exposure_s`` at ``camera_hz``. A frame exposed while the device stood is
the board rendered at the stop's true pose (:func:`~spherical_calib.vision.render.render_clean`,
once per stop) with fresh pixel noise; one exposed during a motion is the mean of
``motion_samples`` renders over the exposure (it shows the board moving, blurred). The
camera's header stamps are its true times plus ``clock_offset_s`` (its clock runs ahead): the
offset the import should find is ``-clock_offset_s``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spherical_calib.acquisition.simulated import ENCODER_NOISE
from spherical_calib.simulation import Device
from spherical_calib.vision.camera import Camera
from spherical_calib.vision.render import RenderOptions, add_noise_and_quantise, render_clean

#: Epoch of the simulated header stamps, ns (any time: the import uses differences).
EPOCH_NS = 1_766_000_000 * 1_000_000_000


@dataclass(frozen=True)
class SimulatedRecording:
    """A recording of a simulated device and its truth.

    Attributes:
        truth: The true device and scene.
        camera: The camera. target: The board.
        stops: True joints at each stop, rad or m. Shape (S, J).
        stop_intervals: True (start, end) of each stop, s. Shape (S, 2).
        joint_times: Joint stamps (true times), s. Shape (N,).
        readings: Joint readings. Shape (N, J).
        frame_times: True mid-exposure time of each frame, s. Shape (F,).
        clock_offset_s: The camera's stamps minus its true times, s.
        move_s: Duration of each motion, s. Shape (S - 1,).
        exposure_s, motion_samples, render, seed: How it was made.
    """

    truth: Device
    camera: Camera
    target: object
    stops: np.ndarray
    stop_intervals: np.ndarray
    joint_times: np.ndarray
    readings: np.ndarray
    frame_times: np.ndarray
    clock_offset_s: float
    move_s: np.ndarray
    exposure_s: float
    motion_samples: int
    render: RenderOptions = field(default_factory=RenderOptions)
    seed: int = 0

    @property
    def camera_stamps(self) -> np.ndarray:
        """The frames' header stamps (the camera's clock), s. Shape (F,)."""
        return self.frame_times + self.clock_offset_s

    def joints_at(self, t: np.ndarray) -> np.ndarray:
        """True joints at times t (N,) -> (N, J)."""
        t = np.asarray(t, float)
        k = np.clip(
            np.searchsorted(self.stop_intervals[:, 0], t, side="right") - 1, 0, len(self.stops) - 1
        )
        q = self.stops[k].copy()
        start = self.stop_intervals[k, 1]
        moving = (t > start) & (k + 1 < len(self.stops))
        s = np.clip((t[moving] - start[moving]) / self.move_s[k[moving]], 0.0, 1.0)
        w = 0.5 * (1.0 - np.cos(np.pi * s))
        nxt = self.stops[np.minimum(k[moving] + 1, len(self.stops) - 1)]
        q[moving] = q[moving] + w[:, None] * (nxt - q[moving])
        if self.truth.model.kind == "known-poses":  # a path between the poses: unit quaternions
            q[:, 3:] /= np.linalg.norm(q[:, 3:], axis=1, keepdims=True)
        return q

    def still_at(self, t0: float, t1: float) -> int | None:
        """The stop during which the device stood all of [t0, t1], or None."""
        inside = np.flatnonzero(
            (self.stop_intervals[:, 0] <= t0) & (t1 <= self.stop_intervals[:, 1])
        )
        return int(inside[0]) if inside.size else None

    def frames(self) -> Iterator[np.ndarray]:
        """The frames, rendered one at a time (8-bit grayscale)."""
        cache: dict[int, np.ndarray] = {}
        half = 0.5 * self.exposure_s
        opts = self.render
        kw = dict(
            blur_sigma_px=opts.blur_sigma_px,
            illumination=opts.illumination,
            black_level=opts.black_level,
            white_level=opts.white_level,
            background_level=opts.background_level,
            margin_squares=opts.margin_squares,
        )
        for k, t in enumerate(self.frame_times):
            rng = np.random.default_rng([self.seed, 1, k])
            stop = self.still_at(t - half, t + half)
            if stop is not None:
                if stop not in cache:
                    T = self.truth.T_cam_target(self.stops[stop][None])[0]
                    cache = {stop: render_clean(T, self.target, self.camera, **kw)}
                clean = cache[stop]
            else:
                ts = t + np.linspace(-half, half, self.motion_samples)
                T = self.truth.T_cam_target(self.joints_at(ts))
                clean = np.mean(
                    [render_clean(Ti, self.target, self.camera, **kw) for Ti in T], axis=0
                )
            yield add_noise_and_quantise(clean, opts.noise_std, rng)


def simulate_recording(
    truth: Device,
    camera: Camera,
    target,
    stops: np.ndarray,
    *,
    still_s: float = 1.2,
    move_s: float = 0.6,
    camera_hz: float = 10.0,
    joint_hz: float = 100.0,
    clock_offset_s: float = 0.04,
    encoder_sigma: float | np.ndarray = ENCODER_NOISE[0],
    exposure_s: float = 0.02,
    motion_samples: int = 2,
    render: RenderOptions | None = None,
    seed: int = 0,
) -> SimulatedRecording:
    """A simulated recording (module docstring) of a device standing at ``stops`` (true
    joints, (S, J)) in turn."""
    stops = np.asarray(stops, float)
    rng = np.random.default_rng([seed, 0])
    stills = still_s * rng.uniform(0.8, 1.25, len(stops))
    moves = move_s * rng.uniform(0.8, 1.25, len(stops) - 1)
    starts = np.concatenate([[0.0], np.cumsum(stills[:-1] + moves)])
    intervals = np.stack([starts, starts + stills], axis=1)
    duration = intervals[-1, 1]
    jt = np.arange(0.0, duration, 1.0 / joint_hz)
    jt = jt + rng.uniform(-0.1, 0.1, jt.shape) / joint_hz  # a little jitter
    jt = np.sort(np.clip(jt, 0.0, duration))
    rec = SimulatedRecording(
        truth,
        camera,
        target,
        stops,
        intervals,
        jt,
        np.zeros((0,)),
        np.zeros(0),
        float(clock_offset_s),
        moves,
        float(exposure_s),
        int(motion_samples),
        render or RenderOptions(),
        int(seed),
    )
    sigma = np.broadcast_to(np.asarray(encoder_sigma, float), (stops.shape[1],))
    readings = rec.joints_at(jt) + rng.normal(size=(len(jt), stops.shape[1])) * sigma
    if truth.model.kind == "known-poses":
        readings[:, 3:] /= np.linalg.norm(readings[:, 3:], axis=1, keepdims=True)
    phase = rng.uniform(0.0, 1.0 / camera_hz)
    ft = np.arange(phase, duration - exposure_s, 1.0 / camera_hz)
    object.__setattr__(rec, "readings", readings)
    object.__setattr__(rec, "frame_times", ft)
    return rec


def _ns(t: np.ndarray) -> np.ndarray:
    return EPOCH_NS + np.round(np.asarray(t, float) * 1e9).astype(np.int64)


def write_bag(
    path: str | os.PathLike,
    recording: SimulatedRecording,
    *,
    storage: str = "sqlite3",
    image_format: str = "mono8",
    image_topic: str = "/camera/image_raw",
    joints_topic: str = "/joint_states",
    joint_names: tuple[str, ...] | None = None,
    frames: Iterator[np.ndarray] | None = None,
    pose_type: str | None = None,
) -> Path:
    """Write a recording as a ROS bag with ``rosbags``.

    Args:
        path: A ``.bag`` file (``storage="ros1"``) or a ROS 2 bag folder (``"sqlite3"`` or
            ``"mcap"``).
        image_format: ``mono8``, ``bgr8``, ``rgb8`` (Image) or ``png``, ``jpeg``
            (CompressedImage).
        joint_names: The names in the JointState messages (default the mechanism's).
        frames: The pictures (default ``recording.frames()``).
        pose_type: For a known-poses device, ``"PoseStamped"`` or ``"TransformStamped"``: the
            readings (bx..bqz) are written as those messages on ``joints_topic``.
    """
    from rosbags.typesys import Stores, get_typestore

    from spherical_calib.vision.frames import encode_picture

    ros1 = storage == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    compressed = image_format in ("png", "jpeg")
    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    names = list(joint_names or recording.truth.model.joint_names)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr

    def header(ns: int, frame: str, seq: int):
        stamp = Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))
        return (
            Header(seq=seq, stamp=stamp, frame_id=frame)
            if ros1
            else Header(stamp=stamp, frame_id=frame)
        )

    def image_msg(gray: np.ndarray, ns: int, seq: int):
        h, w = gray.shape
        if compressed:
            ext = ".png" if image_format == "png" else ".jpg"
            data = np.frombuffer(encode_picture(gray, ext), np.uint8)
            return T[image_type](header=header(ns, "camera", seq), format=image_format, data=data)
        if image_format == "mono8":
            data, step = gray.reshape(-1), w
        else:
            rgb = np.repeat(gray[:, :, None], 3, axis=2)
            data, step = rgb.reshape(-1), 3 * w
        return T[image_type](
            header=header(ns, "camera", seq),
            height=h,
            width=w,
            encoding=image_format,
            is_bigendian=0,
            step=step,
            data=data,
        )

    jt, js = _ns(recording.joint_times), recording.readings
    ft = _ns(recording.camera_stamps)
    JointState = T["sensor_msgs/msg/JointState"]
    path = Path(path)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
    frames = recording.frames() if frames is None else frames
    with writer:
        ci = writer.add_connection(image_topic, image_type, typestore=ts)
        PoseType = T[f"geometry_msgs/msg/{pose_type}"] if pose_type else JointState
        cj = writer.add_connection(joints_topic, PoseType.__msgtype__, typestore=ts)

        def joint_state(j: int) -> None:
            if pose_type is not None:
                p = js[j]
                if pose_type == "PoseStamped":
                    body = T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                        orientation=T["geometry_msgs/msg/Quaternion"](
                            x=p[4], y=p[5], z=p[6], w=p[3]
                        ),
                    )
                    msg = PoseType(header=header(int(jt[j]), "base", j), pose=body)
                else:
                    body = T["geometry_msgs/msg/Transform"](
                        translation=T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
                        rotation=T["geometry_msgs/msg/Quaternion"](x=p[4], y=p[5], z=p[6], w=p[3]),
                    )
                    msg = PoseType(
                        header=header(int(jt[j]), "base", j),
                        child_frame_id="platform",
                        transform=body,
                    )
                writer.write(cj, int(jt[j]), serialize(msg, PoseType.__msgtype__))
                return
            msg = JointState(
                header=header(int(jt[j]), "base", j),
                name=names,
                position=js[j].astype(float),
                velocity=np.zeros(0),
                effort=np.zeros(0),
            )
            writer.write(cj, int(jt[j]), serialize(msg, JointState.__msgtype__))

        j = 0
        for k, gray in enumerate(frames):
            while j < len(jt) and jt[j] <= ft[k]:
                joint_state(j)
                j += 1
            writer.write(ci, int(ft[k]), serialize(image_msg(gray, int(ft[k]), k), image_type))
        for i in range(j, len(jt)):
            joint_state(i)
    return path


def write_video_and_log(
    video: str | os.PathLike,
    log: str | os.PathLike,
    recording: SimulatedRecording,
    frames: Iterator[np.ndarray] | None = None,
) -> None:
    """Write a recording as a lossless video (frame times from its frame rate: the camera's
    clock starting at its first frame) and ``LOG.csv`` (``t,<joint names>``, on the video's
    clock, i.e. offset as the camera's stamps are); ``frames`` as for :func:`write_bag`."""
    from spherical_calib.vision.frames import write_video

    ft = recording.camera_stamps
    rate = 1.0 / float(np.median(np.diff(ft)))
    w, h = recording.camera.image_size
    write_video(video, recording.frames() if frames is None else frames, rate, (w, h))
    names = recording.truth.model.joint_names
    lines = ["t," + ",".join(names)]
    t = recording.joint_times - ft[0]
    lines += [
        f"{float(tk)!r}," + ",".join(repr(float(v)) for v in q)
        for tk, q in zip(t, recording.readings, strict=True)
    ]
    Path(log).write_text("\n".join(lines) + "\n", encoding="utf-8")
