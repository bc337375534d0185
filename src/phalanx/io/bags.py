"""ROS 2 bags (rosbag2: MCAP or sqlite3) out of a run's result, and robot tracks out of a bag.

Written with the ``rosbags`` library (pure Python; ``pip install "phalanx[ros]"``), which
writes both storage formats and reads them back without a ROS 2 installation.

**Export** (:func:`export_bag`). For every record of a result.nc (time t [s] from the
``start`` stamp, nanoseconds in the bag) and robot i (numbered from 1, namespace
``ns = namespace.format(i=i)``, ``robot_{i}`` by default):

- ``/{ns}/odom`` nav_msgs/msg/Odometry: ``header.frame_id = odom_frame``, ``child_frame_id =
  {ns}/{base_frame}``, pose (x, y, 0) with the yaw quaternion (0, 0, sin(theta/2),
  cos(theta/2)), twist in the child frame (linear.x = v [m/s], angular.z = omega [rad/s]);
- ``/{ns}/cmd_vel`` geometry_msgs/msg/Twist: the velocity command: the controller's velocity
  reference where the run recorded one (``ctrl_v_ref``, ``ctrl_w_ref`` of the kinematic
  baseline), else the velocity the robot reached at the next record under the command
  (a force-commanded run has no velocity command of its own);
- ``/{ns}/cmd_wrench`` geometry_msgs/msg/WrenchStamped: the input that reached the robot,
  force.x = F [N], torque.z = tau [N m] (what :mod:`phalanx.studies.identify` fits);
- ``/tf`` tf2_msgs/msg/TFMessage: ``odom_frame -> {ns}/{base_frame}`` for all robots;
- ``/phalanx/lookahead`` visualization_msgs/msg/MarkerArray: a SPHERE per robot at its
  look-ahead point z (10)-(11);
- ``/phalanx/target_formation`` visualization_msgs/msg/MarkerArray: the target points as a
  SPHERE_LIST, placed on the present look-ahead points by the best rigid fit (rotation and
  translation, Kabsch) for distance and bearing formations, by translation for
  displacement formations (their targets are fixed in orientation);
- ``/clock`` rosgraph_msgs/msg/Clock.

**Import** (:func:`read_tracks`). Pose sources, per robot: nav_msgs/msg/Odometry,
geometry_msgs/msg/PoseStamped (motion capture) or the ``/tf`` transforms of a child frame
``{ns}/base_link`` (or ``{ns}``); command sources: geometry_msgs/msg/Twist or TwistStamped.
A robot's name is its topic's namespace (``/tb3_2/odom`` -> ``tb3_2``) or its frame's prefix.
Times are the messages' header stamps (the bag's receive times for a message without a
header, e.g. Twist, or with ``clock="bag"``). Wrench or WrenchStamped topics are the
inputs (F, tau) that :mod:`phalanx.studies.identify` fits. Refused, with one line naming the
topic or message and the fix (:class:`BagError`): a file that is not a bag, no pose topic, a NaN
pose, stamps that go back or repeat. Gaps (an interval more than 5 times the topic's median
interval) and forward clock jumps are reported (:attr:`Tracks.gaps`), not hidden.

:func:`resample` puts the robots on one clock (a regular grid over the span every robot
covers): poses interpolated linearly (headings unwrapped), velocities from Odometry twists
(interpolated) or from the poses (the arc velocity of :func:`phalanx.live.arc_velocity`'s
form, by central differences), commands held from the last one before each time.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from phalanx.errors import PhalanxError

POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped")
TF_TYPE = "tf2_msgs/msg/TFMessage"
TWIST_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
WRENCH_TYPES = ("geometry_msgs/msg/Wrench", "geometry_msgs/msg/WrenchStamped")
STORAGES = ("mcap", "sqlite3")
GAP_FACTOR = 5.0


class BagError(PhalanxError, ValueError):
    """A bag that cannot be read or used as asked: one line naming the topic and the fix."""


def _rosbags():
    try:
        import rosbags.rosbag2  # noqa: F401
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise BagError('ROS 2 bags need the rosbags library: pip install "phalanx[ros]"'
                       ) from None
    return get_typestore(Stores.ROS2_HUMBLE)


# --- export -----------------------------------------------------------------------------


def _kabsch(src: np.ndarray, dst: np.ndarray, rotate: bool) -> np.ndarray:
    """src (N, 2) moved onto dst (N, 2) by the least-squares rigid motion (rotation when
    ``rotate``, then translation)."""
    cs, cd = src.mean(0), dst.mean(0)
    a, b = src - cs, dst - cd
    if not rotate:
        return a + cd
    h = a.T @ b
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, d]) @ u.T
    return a @ rot.T + cd


def _velocity_commands(ds) -> tuple[np.ndarray, np.ndarray]:
    """(v_cmd, w_cmd), each (R, N): the run's velocity reference, else the next record's
    velocity (the last record's own)."""
    if "ctrl_v_ref" in ds and "ctrl_w_ref" in ds:
        return np.asarray(ds["ctrl_v_ref"]), np.asarray(ds["ctrl_w_ref"])
    v, w = np.asarray(ds["v"]), np.asarray(ds["omega"])
    return np.concatenate([v[1:], v[-1:]]), np.concatenate([w[1:], w[-1:]])


def export_bag(result, out: str | Path, *, storage: str = "mcap",
               namespace: str = "robot_{i}", odom_frame: str = "odom",
               base_frame: str = "base_link", start: float = 0.0) -> dict:
    """Write a run as a rosbag2 folder ``out`` (it must not exist; written beside it and
    renamed into place when complete).

    Parameters
    ----------
    result : phalanx.io.results.Result
        The run (:func:`phalanx.io.results.load_result`).
    out : str or Path
        The bag folder to make.
    storage : str
        ``"mcap"`` (ROS 2's default since Iron) or ``"sqlite3"``.
    namespace : str
        Each robot's namespace, ``{i}`` its number from 1.
    odom_frame, base_frame : str
        The fixed frame and each robot's body frame (``{ns}/{base_frame}``).
    start : float
        Stamp of the run's t = 0 [s since the epoch].

    Returns
    -------
    dict
        {topic: (message type, count)} of what was written.
    """
    import json
    import os
    import shutil

    ts = _rosbags()
    from rosbags.rosbag2 import StoragePlugin, Writer

    if storage not in STORAGES:
        raise BagError(f"--storage {storage}: use one of {', '.join(STORAGES)}")
    if "{i}" not in namespace:
        raise BagError(f"--namespace {namespace!r}: put {{i}} (the robot's number) in it, "
                       "e.g. robot_{i}")
    if not math.isfinite(start) or start < 0:
        raise BagError(f"--start {start}: give a time >= 0 [s since the epoch]")
    out = Path(out)
    if out.exists():
        raise BagError(f"{out}: exists already: give a new folder for the bag")
    ds = result.dataset
    t = np.asarray(ds["time"], float)
    x, y, th = (np.asarray(ds[k], float) for k in ("x", "y", "theta"))
    v, w = np.asarray(ds["v"], float), np.asarray(ds["omega"], float)
    z = np.asarray(ds["z"], float)
    R, n = x.shape
    v_cmd, w_cmd = _velocity_commands(ds)
    u = np.asarray(ds["u"], float)
    targets = np.asarray(ds["target_points"], float)
    kind = (json.loads(ds.attrs.get("scenario", "{}")).get("formation") or {}).get(
        "kind", "distance")
    names = [namespace.format(i=i + 1) for i in range(n)]
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Point, Quat = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    Pose, Vec = T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/Vector3"]
    Twist = T["geometry_msgs/msg/Twist"]
    Marker, Color = T["visualization_msgs/msg/Marker"], T["std_msgs/msg/ColorRGBA"]
    Duration = T["builtin_interfaces/msg/Duration"]
    zero36 = np.zeros(36)

    def stamp(sec: float):
        ns_ = int(round(sec * 1e9))
        return Time(sec=ns_ // 1_000_000_000, nanosec=ns_ % 1_000_000_000), ns_

    def marker(hdr, ns_, mid, mtype, pose, scale, color, points=()):
        return Marker(
            header=hdr, ns=ns_, id=mid, type=mtype, action=0, pose=pose,
            scale=Vec(x=scale, y=scale, z=scale), color=Color(*color), lifetime=Duration(0, 0),
            frame_locked=False, points=list(points), colors=[], texture_resource="",
            texture=T["sensor_msgs/msg/CompressedImage"](header=hdr, format="",
                                                         data=np.zeros(0, np.uint8)),
            uv_coordinates=[], text="", mesh_resource="",
            mesh_file=T["visualization_msgs/msg/MeshFile"](filename="",
                                                           data=np.zeros(0, np.uint8)),
            mesh_use_embedded_materials=False,
        )

    identity = Pose(position=Point(0.0, 0.0, 0.0), orientation=Quat(0.0, 0.0, 0.0, 1.0))
    tmp = out.parent / f".{out.name}.phalanx-tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    counts: dict[str, list] = {}
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    try:
        with Writer(tmp, version=9, storage_plugin=plugin) as bag:
            conns = {}

            def conn(topic, msgtype):
                if topic not in conns:
                    conns[topic] = bag.add_connection(topic, msgtype, typestore=ts)
                    counts[topic] = [msgtype, 0]
                return conns[topic]

            def put(topic, msgtype, msg, when):
                bag.write(conn(topic, msgtype), when, ts.serialize_cdr(msg, msgtype))
                counts[topic][1] += 1

            for k in range(R):
                st, when = stamp(start + float(t[k]))
                put("/clock", "rosgraph_msgs/msg/Clock", T["rosgraph_msgs/msg/Clock"](clock=st),
                    when)
                hdr = Header(stamp=st, frame_id=odom_frame)
                tfs = []
                for i, name in enumerate(names):
                    q = Quat(0.0, 0.0, math.sin(0.5 * th[k, i]), math.cos(0.5 * th[k, i]))
                    pose = Pose(position=Point(x[k, i], y[k, i], 0.0), orientation=q)
                    child = f"{name}/{base_frame}"
                    odom = T["nav_msgs/msg/Odometry"](
                        header=hdr, child_frame_id=child,
                        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose,
                                                                       covariance=zero36),
                        twist=T["geometry_msgs/msg/TwistWithCovariance"](
                            twist=Twist(linear=Vec(v[k, i], 0.0, 0.0),
                                        angular=Vec(0.0, 0.0, w[k, i])), covariance=zero36),
                    )
                    put(f"/{name}/odom", "nav_msgs/msg/Odometry", odom, when)
                    cmd = Twist(linear=Vec(float(v_cmd[k, i]), 0.0, 0.0),
                                angular=Vec(0.0, 0.0, float(w_cmd[k, i])))
                    put(f"/{name}/cmd_vel", "geometry_msgs/msg/Twist", cmd, when)
                    wrench = T["geometry_msgs/msg/WrenchStamped"](
                        header=Header(stamp=st, frame_id=child),
                        wrench=T["geometry_msgs/msg/Wrench"](
                            force=Vec(float(u[k, i, 0]), 0.0, 0.0),
                            torque=Vec(0.0, 0.0, float(u[k, i, 1]))))
                    put(f"/{name}/cmd_wrench", "geometry_msgs/msg/WrenchStamped", wrench, when)
                    tfs.append(T["geometry_msgs/msg/TransformStamped"](
                        header=hdr, child_frame_id=child,
                        transform=T["geometry_msgs/msg/Transform"](
                            translation=Vec(x[k, i], y[k, i], 0.0), rotation=q)))
                put("/tf", TF_TYPE, T[TF_TYPE](transforms=tfs), when)
                look = [marker(hdr, "lookahead", i, 2,
                               Pose(position=Point(z[k, i, 0], z[k, i, 1], 0.0),
                                    orientation=identity.orientation), 0.05,
                               (1.0, 0.5, 0.0, 1.0)) for i in range(n)]
                put("/phalanx/lookahead", "visualization_msgs/msg/MarkerArray",
                    T["visualization_msgs/msg/MarkerArray"](markers=look), when)
                placed = _kabsch(targets, z[k], rotate=kind != "displacement")
                tgt = marker(hdr, "target_formation", 0, 7, identity, 0.08, (0.2, 0.6, 1.0, 0.6),
                             [Point(float(a), float(b), 0.0) for a, b in placed])
                put("/phalanx/target_formation", "visualization_msgs/msg/MarkerArray",
                    T["visualization_msgs/msg/MarkerArray"](markers=[tgt]), when)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {k: tuple(c) for k, c in counts.items()}


# --- import -----------------------------------------------------------------------------


@dataclass
class Track:
    """One topic's samples: t (M,) [s], values (M, k), the source topic and its type."""

    topic: str
    msgtype: str
    t: np.ndarray
    values: np.ndarray


@dataclass
class Tracks:
    """What a bag holds per robot: ``poses[name]`` (values x, y, theta and, for Odometry,
    v, omega), ``commands[name]`` (values v, omega; may be empty), ``gaps``: one line per
    gap or forward clock jump found, ``topics``: {topic: type} of the whole bag,
    ``wrenches[name]`` (values F, tau; may be empty)."""

    poses: dict[str, Track]
    commands: dict[str, Track]
    gaps: list[str] = field(default_factory=list)
    wrenches: dict[str, Track] = field(default_factory=dict)
    topics: dict[str, str] = field(default_factory=dict)

    @property
    def robots(self) -> list[str]:
        return list(self.poses)


def _natural(name: str):
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def _robot_of_topic(topic: str) -> str:
    parts = [p for p in topic.split("/") if p]
    return "/".join(parts[:-1]) if len(parts) > 1 else parts[0] if parts else topic


def _robot_of_frame(frame: str) -> str | None:
    parts = [p for p in frame.strip("/").split("/") if p]
    if not parts:
        return None
    if parts[-1] in ("base_link", "base_footprint") and len(parts) > 1:
        return "/".join(parts[:-1])
    if len(parts) == 1 and parts[0] not in ("base_link", "base_footprint", "odom", "map",
                                            "world"):
        return parts[0]
    return None


def _yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _stamp(msg, received: int, clock: str) -> float:
    hdr = getattr(msg, "header", None)
    if clock == "header" and hdr is not None:
        s = hdr.stamp.sec + 1e-9 * hdr.stamp.nanosec
        if s > 0:
            return s
    return 1e-9 * received


def _check_times(track: Track, gaps: list[str], clock: str) -> None:
    t = track.t
    if t.size < 2:
        raise BagError(f"{track.topic}: {t.size} message(s): a track needs at least 2; "
                       "record longer or leave this robot out (--robots)")
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        what = "repeats the stamp of" if d[bad[0]] == 0 else "is stamped before"
        other = ("re-record with a monotonic clock" if clock == "bag" else
                 "fix the publisher's stamps or pass --clock bag (the bag's receive times)")
        raise BagError(f"{track.topic}: message {k} {what} message {k - 1} "
                       f"(t = {t[k]:.9f} s): {other}")
    med = float(np.median(d))
    for k in np.flatnonzero(d > GAP_FACTOR * med):
        gaps.append(f"{track.topic}: no message for {d[k]:.3f} s after t = "
                    f"{t[k] - t[0]:.3f} s ({d[k] / med:.0f} times its median interval "
                    f"{med:.4f} s)")


def read_tracks(bag: str | Path, *, topics: list[str] | None = None,
                robots: list[str] | None = None, clock: str = "header") -> Tracks:
    """Read the robots' poses and commands from a rosbag2 folder (or an .mcap / .db3 file).

    Parameters
    ----------
    bag : str or Path
        The bag.
    topics : list of str or None
        Use these topics (pose topics; Twist topics are taken as commands, ``/tf`` as TF
        poses); None: every topic of a known type.
    robots : list of str or None
        Keep these robots, in this order (their names: namespaces or frame prefixes);
        None: all found, in natural order (robot_2 before robot_10).
    clock : str
        ``"header"`` (message stamps) or ``"bag"`` (receive times).

    Returns
    -------
    Tracks
    """
    ts = _rosbags()
    from rosbags.highlevel import AnyReader

    if clock not in ("header", "bag"):
        raise BagError(f"--clock {clock}: use header or bag")
    path = Path(bag)
    if not path.exists():
        raise BagError(f"{path}: no such bag: check the path")
    if path.is_file() and path.suffix in (".mcap", ".db3"):
        path = path.parent
    try:
        reader = AnyReader([path], default_typestore=ts)
        reader.open()
    except Exception as e:  # noqa: BLE001 - a corrupt or foreign file: one line
        msg = " ".join(str(e).split()) or type(e).__name__
        raise BagError(f"{bag}: not a readable rosbag2 ({msg[:160]}): give the bag's folder "
                       "(with metadata.yaml) or its .mcap file") from None
    try:
        all_topics = {c.topic: c.msgtype for c in reader.connections}
        if topics:
            missing = [tp for tp in topics if tp not in all_topics]
            if missing:
                raise BagError(f"--topics {missing[0]}: not in the bag: use one of "
                               f"{', '.join(sorted(all_topics)) or '(none)'}")
            chosen = [c for c in reader.connections if c.topic in topics]
        else:
            chosen = [c for c in reader.connections
                      if c.msgtype in POSE_TYPES + TWIST_TYPES + WRENCH_TYPES + (TF_TYPE,)]
        pose_raw: dict[str, dict] = {}
        cmd_raw: dict[str, dict] = {}
        wrench_raw: dict[str, dict] = {}
        tf_raw: dict[str, dict] = {}
        try:
            for c, received, raw in reader.messages(connections=chosen):
                msg = reader.deserialize(raw, c.msgtype)
                if c.msgtype in POSE_TYPES:
                    p = msg.pose.pose if c.msgtype == POSE_TYPES[0] else msg.pose
                    row = [p.position.x, p.position.y, _yaw(p.orientation)]
                    if c.msgtype == POSE_TYPES[0]:
                        row += [msg.twist.twist.linear.x, msg.twist.twist.angular.z]
                    d = pose_raw.setdefault(c.topic, {"type": c.msgtype, "t": [], "v": []})
                    d["t"].append(_stamp(msg, received, clock))
                    d["v"].append(row)
                elif c.msgtype in TWIST_TYPES:
                    tw = msg.twist if c.msgtype == TWIST_TYPES[1] else msg
                    d = cmd_raw.setdefault(c.topic, {"type": c.msgtype, "t": [], "v": []})
                    d["t"].append(_stamp(msg, received, clock))
                    d["v"].append([tw.linear.x, tw.angular.z])
                elif c.msgtype in WRENCH_TYPES:
                    wr = msg.wrench if c.msgtype == WRENCH_TYPES[1] else msg
                    d = wrench_raw.setdefault(c.topic, {"type": c.msgtype, "t": [], "v": []})
                    d["t"].append(_stamp(msg, received, clock))
                    d["v"].append([wr.force.x, wr.torque.z])
                elif c.msgtype == TF_TYPE:
                    for tr in msg.transforms:
                        name = _robot_of_frame(tr.child_frame_id)
                        if name is None:
                            continue
                        d = tf_raw.setdefault(name, {"type": TF_TYPE, "t": [], "v": [],
                                                     "topic": f"{c.topic} ({tr.child_frame_id})"})
                        d["t"].append(_stamp(tr, received, clock))
                        tl = tr.transform.translation
                        d["v"].append([tl.x, tl.y, _yaw(tr.transform.rotation)])
        except BagError:
            raise
        except Exception as e:  # noqa: BLE001 - a message that does not decode
            msg = " ".join(str(e).split()) or type(e).__name__
            raise BagError(f"{bag}: a message does not decode ({msg[:160]}): the file is "
                           "damaged; re-record or repair it (ros2 bag reindex)") from None
    finally:
        reader.close()
    poses: dict[str, Track] = {}
    sources: dict[str, str] = {}
    rank = {POSE_TYPES[0]: 0, POSE_TYPES[1]: 1, TF_TYPE: 2}
    candidates = [(_robot_of_topic(tp), tp, d) for tp, d in pose_raw.items()]
    candidates += [(name, d["topic"], d) for name, d in tf_raw.items()]
    for name, topic, d in sorted(candidates, key=lambda c: rank[c[2]["type"]]):
        if name in poses:
            continue  # Odometry before PoseStamped before TF
        vals = np.asarray(d["v"], float)
        tt = np.asarray(d["t"], float)
        bad = np.flatnonzero(~np.all(np.isfinite(vals), axis=1))
        if bad.size:
            raise BagError(f"{topic}: message {int(bad[0])} has a non-finite pose "
                           f"({', '.join(f'{a:g}' for a in vals[bad[0]][:3])}): drop it from the "
                           "recording or leave this robot out (--robots)")
        poses[name] = Track(topic, d["type"], tt, vals)
        sources[name] = topic
    if not poses:
        found = ", ".join(f"{tp} ({ty})" for tp, ty in sorted(all_topics.items())) or "none"
        raise BagError(f"{bag}: no pose topic (nav_msgs/msg/Odometry, geometry_msgs/msg/"
                       f"PoseStamped or /tf with <robot>/base_link frames) among its topics: "
                       f"{found}: record one, or name it with --topics")
    wrenches: dict[str, Track] = {}
    for tp, d in wrench_raw.items():
        name = _robot_of_topic(tp)
        if name in wrenches:
            raise BagError(f"{tp}: a second wrench topic for robot {name} (also "
                           f"{wrenches[name].topic}): name the one to use with --topics")
        wrenches[name] = Track(tp, d["type"], np.asarray(d["t"], float),
                               np.asarray(d["v"], float))
    commands: dict[str, Track] = {}
    for tp, d in cmd_raw.items():
        name = _robot_of_topic(tp)
        vals = np.asarray(d["v"], float)
        if not np.all(np.isfinite(vals)):
            k = int(np.flatnonzero(~np.all(np.isfinite(vals), axis=1))[0])
            raise BagError(f"{tp}: message {k} has a non-finite command: drop it from the "
                           "recording")
        if name in commands:
            raise BagError(f"{tp}: a second command topic for robot {name} (also "
                           f"{commands[name].topic}): name the one to use with --topics")
        commands[name] = Track(tp, d["type"], np.asarray(d["t"], float), vals)
    names = sorted(poses, key=_natural)
    if robots:
        unknown = [r for r in robots if r not in poses]
        if unknown:
            raise BagError(f"--robots {unknown[0]}: no pose for this robot in the bag: use "
                           f"some of {', '.join(names)}")
        names = list(robots)
    poses = {k: poses[k] for k in names}
    extra = sorted(set(commands) - set(poses), key=_natural)
    if extra and not robots:
        raise BagError(f"{commands[extra[0]].topic}: commands for robot {extra[0]}, which has "
                       f"no pose topic: record its pose, or pick robots with --robots")
    commands = {k: commands[k] for k in names if k in commands}
    if commands and len(commands) != len(poses):
        lacking = [k for k in names if k not in commands]
        raise BagError(f"robot {lacking[0]} ({poses[lacking[0]].topic}) has no command topic "
                       f"while {len(commands)} others have: record its cmd_vel, leave it out "
                       "(--robots), or give only pose topics (--topics)")
    wrenches = {k: wrenches[k] for k in names if k in wrenches}
    gaps: list[str] = []
    for tr in list(poses.values()) + list(commands.values()) + list(wrenches.values()):
        _check_times(tr, gaps, clock)
    return Tracks(poses, commands, gaps, wrenches=wrenches, topics=all_topics)


@dataclass
class Resampled:
    """Tracks on one clock: t (R,) [s from the common start], plant (R, N, 5), commands
    (R, N, 2) (v, omega) or None, t0 the start [s on the bag's clock], period [s], wrenches
    (R, N, 2) (F, tau) or None."""

    t: np.ndarray
    plant: np.ndarray
    commands: np.ndarray | None
    t0: float
    period: float
    wrenches: np.ndarray | None = None


def resample(tracks: Tracks, period: float | None = None) -> Resampled:
    """The robots on a common regular clock over the span they all cover.

    period [s]: the grid's step; None: the largest of the pose tracks' median intervals.
    """
    names = tracks.robots
    starts = [tracks.poses[k].t[0] for k in names]
    ends = [tracks.poses[k].t[-1] for k in names]
    t0, t1 = max(starts), min(ends)
    if period is None:
        period = max(float(np.median(np.diff(tracks.poses[k].t))) for k in names)
    if not (math.isfinite(period) and period > 0):
        raise BagError(f"--rate: a period of {period} s: give a rate > 0 [Hz]")
    if t1 - t0 < 2 * period:
        first = names[int(np.argmax(starts))]
        last = names[int(np.argmin(ends))]
        raise BagError(f"the robots' pose tracks overlap for {max(t1 - t0, 0):.3f} s only "
                       f"({tracks.poses[first].topic} starts at {t0:.3f} s, "
                       f"{tracks.poses[last].topic} ends at {t1:.3f} s): pick robots recorded "
                       "together (--robots)")
    steps = int(math.floor((t1 - t0) / period + 1e-9))
    grid = t0 + period * np.arange(steps + 1)
    n = len(names)
    plant = np.zeros((steps + 1, n, 5))
    for i, k in enumerate(names):
        tr = tracks.poses[k]
        th = np.unwrap(tr.values[:, 2])
        plant[:, i, 0] = np.interp(grid, tr.t, tr.values[:, 0])
        plant[:, i, 1] = np.interp(grid, tr.t, tr.values[:, 1])
        theta = np.interp(grid, tr.t, th)
        plant[:, i, 2] = np.pi - np.mod(np.pi - theta, 2.0 * np.pi)
        if tr.values.shape[1] >= 5:
            plant[:, i, 3] = np.interp(grid, tr.t, tr.values[:, 3])
            plant[:, i, 4] = np.interp(grid, tr.t, tr.values[:, 4])
        else:  # from the poses: central differences along the heading
            xs, ys = plant[:, i, 0], plant[:, i, 1]
            dx, dy, dth = np.gradient(xs, grid), np.gradient(ys, grid), np.gradient(theta, grid)
            plant[:, i, 3] = dx * np.cos(theta) + dy * np.sin(theta)
            plant[:, i, 4] = dth

    def held(by_robot: dict) -> np.ndarray | None:
        if not by_robot or len(by_robot) != n:
            return None
        out = np.zeros((steps + 1, n, 2))
        for i, k in enumerate(names):
            tr = by_robot[k]
            idx = np.searchsorted(tr.t, grid + 1e-6 * period, side="right") - 1
            out[:, i] = np.where((idx >= 0)[:, None], tr.values[np.maximum(idx, 0)], 0.0)
        return out

    return Resampled(grid - t0, plant, held(tracks.commands), float(t0), float(period),
                     held(tracks.wrenches))
