"""ROS 2 bags: export-bag read back by rosbags' own reader, import-bag reproducing a run's
metrics, the pose sources (Odometry, PoseStamped, TF), gaps, and bad bags refused in one
line with exit code 2 and nothing written."""

import json
import math

import numpy as np
import pytest
from conftest import cli

pytest.importorskip("rosbags")

from rosbags.highlevel import AnyReader  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types

SCENARIO = """
name = "bag_test"
[robots]
count = 6
preset = "turtlebot3_burger"
poses = [[0.9, -1.2, 0.3], [1.35, 0.6, 2.0], [-1.5, 1.5, -0.8], [-0.75, -0.3, 1.2],
         [0.15, 1.35, -2.5], [-1.05, -1.35, 0.5]]
[formation]
shape = "hexagon"
radius = 1.0
[controller]
kind = "kinematic"
limits = "turtlebot3_burger"
[simulation]
loop = "sampled"
dt = 0.05
substeps = 5
duration = 12.0
[outputs]
plots = true
report = true
"""

COMPARED = ["final_potential", "shape_error", "settling_time_s", "min_distance", "peak_force",
            "peak_torque", "centroid_drift", "collisions", "min_clearance",
            "peak_wheel_speed_ratio", "duration_s"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run written by 'phalanx run', its bags (MCAP and sqlite3)."""
    import phalanx
    from phalanx.io.bags import export_bag

    d = tmp_path_factory.mktemp("bags")
    sc = d / "scenario.toml"
    sc.write_text(SCENARIO)
    res = phalanx.run(phalanx.load_scenario(sc))
    res.save(d / "result.nc")
    counts = {s: export_bag(res, d / f"bag_{s}", storage=s) for s in ("mcap", "sqlite3")}
    return d, res, counts


def read_all(path):
    out = {}
    with AnyReader([path], default_typestore=TS) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for c, stamp, raw in reader.messages():
            out.setdefault(c.topic, []).append((stamp, reader.deserialize(raw, c.msgtype)))
    return types, out


def yaw(q):
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y**2 + q.z**2))


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_exported_bag_is_read_back_with_the_right_types_and_counts(run, storage):
    d, res, counts = run
    ds = res.dataset
    R, n = ds["x"].shape
    bag = d / f"bag_{storage}"
    assert (bag / "metadata.yaml").exists()
    assert list(bag.glob("*.mcap" if storage == "mcap" else "*.db3"))
    types, msgs = read_all(bag)
    want = {"/clock": "rosgraph_msgs/msg/Clock", "/tf": "tf2_msgs/msg/TFMessage",
            "/phalanx/lookahead": "visualization_msgs/msg/MarkerArray",
            "/phalanx/target_formation": "visualization_msgs/msg/MarkerArray"}
    for i in range(1, n + 1):
        want[f"/robot_{i}/odom"] = "nav_msgs/msg/Odometry"
        want[f"/robot_{i}/cmd_vel"] = "geometry_msgs/msg/Twist"
        want[f"/robot_{i}/cmd_wrench"] = "geometry_msgs/msg/WrenchStamped"
    assert types == want
    assert {k: len(v) for k, v in msgs.items()} == {k: R for k in want}
    assert {k: c for k, (_, c) in counts[storage].items()} == {k: R for k in want}
    # the content: poses, velocities, stamps, frames, transforms
    k = R // 2
    stamp, odom = msgs["/robot_3/odom"][k]
    t = float(ds["time"][k])
    assert stamp == round(t * 1e9)
    assert odom.header.frame_id == "odom" and odom.child_frame_id == "robot_3/base_link"
    p = odom.pose.pose
    np.testing.assert_allclose([p.position.x, p.position.y, yaw(p.orientation)],
                               [ds["x"][k, 2], ds["y"][k, 2], ds["theta"][k, 2]], atol=1e-12)
    np.testing.assert_allclose([odom.twist.twist.linear.x, odom.twist.twist.angular.z],
                               [ds["v"][k, 2], ds["omega"][k, 2]], atol=1e-15)
    tf = msgs["/tf"][k][1]
    assert [tr.child_frame_id for tr in tf.transforms] == [f"robot_{i}/base_link"
                                                          for i in range(1, n + 1)]
    clk = msgs["/clock"][k][1].clock
    assert clk.sec * 10**9 + clk.nanosec == round(t * 1e9)
    cmd = msgs["/robot_3/cmd_vel"][k][1]  # the kinematic baseline's velocity reference
    np.testing.assert_allclose([cmd.linear.x, cmd.angular.z],
                               [ds["ctrl_v_ref"][k, 2], ds["ctrl_w_ref"][k, 2]], atol=1e-15)
    look = msgs["/phalanx/lookahead"][k][1].markers
    np.testing.assert_allclose([[m.pose.position.x, m.pose.position.y] for m in look],
                               np.asarray(ds["z"][k]), atol=1e-12)


def test_target_formation_marker_is_the_target_shape_on_the_robots(run):
    d, res, _ = run
    _, msgs = read_all(d / "bag_mcap")
    ds = res.dataset
    target = np.asarray(ds["target_points"])
    for k in (0, -1):
        pts = np.array([[p.x, p.y] for p in msgs["/phalanx/target_formation"][k][1]
                        .markers[0].points])
        # a rigid motion of the target points: the same pairwise distances
        dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        np.testing.assert_allclose(dist, np.linalg.norm(target[:, None] - target[None], axis=-1),
                                   atol=1e-12)
        # centred on the look-ahead points
        np.testing.assert_allclose(pts.mean(0), np.asarray(ds["z"][k]).mean(0), atol=1e-12)
    # at the end the formation has converged: the fitted target lies on the robots
    z_end = np.asarray(ds["z"][-1])
    assert np.max(np.linalg.norm(pts - z_end, axis=1)) < 0.05


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_importing_an_exported_bag_reproduces_the_runs_metrics(run, capsys, storage):
    from phalanx import load_result

    d, res, _ = run
    out = d / f"imported_{storage}"
    code, _, err = cli(capsys, "import-bag", d / f"bag_{storage}", "--formation",
                       d / "scenario.toml", "--out", out, "-q")
    assert code == 0, err
    got = json.loads((out / "metrics.json").read_text())
    for key in COMPARED:
        a, b = res.metrics[key], got[key]
        if a is None:
            assert b is None, key
        else:
            assert b == pytest.approx(a, rel=1e-6, abs=1e-9), key
    assert got["control_effort"] == pytest.approx(res.metrics["control_effort"], rel=1e-9)
    assert got["bag_gaps"] == 0
    # the same files as 'phalanx run' writes (but the controller's diagnostics, which a
    # bag does not hold), loadable as a result
    if storage == "mcap":
        ran = d / "ran"
        code, _, err = cli(capsys, "run", d / "scenario.toml", "--out", ran, "-q")
        assert code == 0, err
        assert {p.name for p in out.iterdir()} == {p.name for p in ran.iterdir()} - {
            "controller.png"}
    back = load_result(out / "result.nc")
    np.testing.assert_allclose(np.asarray(back.dataset["x"]), np.asarray(res.dataset["x"]),
                               atol=1e-9)
    np.testing.assert_allclose(np.asarray(back.dataset["u"]), np.asarray(res.dataset["u"]),
                               atol=1e-12)
    assert back.dataset.attrs["source"] == "rosbag2"


def strip_topics(bag, out, drop):
    """A copy of a bag without the topics whose type ends with drop."""
    with AnyReader([bag], default_typestore=TS) as r, Writer(
            out, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for c, stamp, raw in r.messages():
            if c.msgtype.endswith(drop):
                continue
            if c.topic not in conns:
                conns[c.topic] = w.add_connection(c.topic, c.msgtype, typestore=TS)
            w.write(conns[c.topic], stamp, raw)
    return out


def test_without_recorded_inputs_they_come_from_the_velocities(run):
    # a bag of odometry and cmd_vel only: (F, tau) by (9) inverted, the mean input over each
    # interval, exact for the sampled loop's held input
    from phalanx.live import result_of_bag

    d, res, _ = run
    bag = strip_topics(d / "bag_mcap", d / "bag_no_wrench", "WrenchStamped")
    got, tracks = result_of_bag(bag, str(d / "scenario.toml"))
    assert not tracks.wrenches
    for key in COMPARED:
        a, b = res.metrics[key], got.metrics[key]
        assert (b is None) if a is None else b == pytest.approx(a, rel=1e-6, abs=1e-9), key
    # the last record's input: the run's is the command at the final state, the bag's the
    # one over the last interval, so the effort differs in its last trapezoid only
    assert got.metrics["control_effort"] == pytest.approx(res.metrics["control_effort"],
                                                          rel=0.01)
    np.testing.assert_allclose(np.asarray(got.dataset["u"])[:-1],
                               np.asarray(res.dataset["u"])[:-1], atol=1e-7)


def test_a_continuous_loop_recorded_every_fifth_step_round_trips(tmp_path):
    import phalanx
    from phalanx.io.bags import export_bag
    from phalanx.live import result_of_bag

    sc = tmp_path / "ex.toml"
    sc.write_text(SCENARIO.replace('kind = "kinematic"', 'kind = "feedback_linearization"')
                  .replace('limits = "turtlebot3_burger"\n', "")
                  .replace('preset = "turtlebot3_burger"', 'preset = "paper"')
                  .replace("poses = [[0.9, -1.2, 0.3], [1.35, 0.6, 2.0], [-1.5, 1.5, -0.8], "
                           "[-0.75, -0.3, 1.2],\n         [0.15, 1.35, -2.5], "
                           "[-1.05, -1.35, 0.5]]",
                           "poses = [[0.6, -0.8, 0.3], [0.9, 0.4, 2.0], [-1.0, 1.0, -0.8], "
                           "[-0.5, -0.2, 1.2], [0.1, 0.9, -2.5], [-0.7, -0.9, 0.5]]")
                  .replace('loop = "sampled"\ndt = 0.05\nsubsteps = 5\nduration = 12.0',
                           'loop = "continuous"\ndt = 0.01\nduration = 3.0\nrecord_every = 5'))
    s = phalanx.load_scenario(sc)
    assert s.simulation.loop == "continuous" and s.controller["kind"] == "feedback_linearization"
    res = phalanx.run(s)
    export_bag(res, tmp_path / "bag")
    got, _ = result_of_bag(tmp_path / "bag", str(sc))
    for key in COMPARED + ["control_effort"]:
        a, b = res.metrics[key], got.metrics[key]
        assert (b is None) if a is None else b == pytest.approx(a, rel=1e-9, abs=1e-12), key


def test_namespace_and_frames_are_configurable_and_found_on_import(run, capsys):
    d, res, _ = run
    bag = d / "bag_named"
    code, _, err = cli(capsys, "export-bag", d / "result.nc", bag, "--namespace", "tb3_{i}",
                       "--odom-frame", "map", "--base-frame", "base_footprint", "-q")
    assert code == 0, err
    types, msgs = read_all(bag)
    assert "/tb3_6/odom" in types and "/robot_1/odom" not in types
    odom = msgs["/tb3_2/odom"][0][1]
    assert odom.header.frame_id == "map" and odom.child_frame_id == "tb3_2/base_footprint"
    from phalanx.io.bags import read_tracks

    tracks = read_tracks(bag, robots=["tb3_2", "tb3_1", "tb3_3", "tb3_4", "tb3_5", "tb3_6"])
    assert tracks.robots[:2] == ["tb3_2", "tb3_1"]
    np.testing.assert_allclose(tracks.poses["tb3_1"].values[:, 0], res.dataset["x"][:, 0])


# --- bags written by hand: other pose sources, gaps, bad input ------------------------


def header(t, frame="odom"):
    ns = int(round(t * 1e9))
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
        sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)


def pose(x, y, th):
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x, y, 0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](0.0, 0.0, math.sin(th / 2),
                                                      math.cos(th / 2)))


def arc_tracks(n=6, duration=4.0, rate=20.0):
    """n robots on circles: x = c + r sin(w t), ... with v = r w, omega = w."""
    t = np.arange(0.0, duration + 1e-9, 1.0 / rate)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    c = 1.5 * np.stack([np.cos(ang), np.sin(ang)], 1)
    r, w = 0.2, 0.5
    th = w * t[:, None] + ang[None]
    x = c[None, :, 0] + r * np.sin(th)
    y = c[None, :, 1] - r * np.cos(th)
    return t, x, y, th, r * w, w


def write_bag(path, kind="odom", n=6, mutate=None, **kw):
    """A bag of n robots moving on arcs, poses as Odometry, PoseStamped or TF."""
    t, x, y, th, v, w = arc_tracks(n, **kw)
    rows = []  # (topic, msgtype, t, msg)
    for k, tk in enumerate(t):
        tfs = []
        for i in range(n):
            p = pose(x[k, i], y[k, i], th[k, i])
            if kind == "odom":
                msg = T["nav_msgs/msg/Odometry"](
                    header=header(tk), child_frame_id=f"robot_{i + 1}/base_link",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=p,
                                                                   covariance=np.zeros(36)),
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](
                        twist=T["geometry_msgs/msg/Twist"](
                            linear=T["geometry_msgs/msg/Vector3"](v, 0.0, 0.0),
                            angular=T["geometry_msgs/msg/Vector3"](0.0, 0.0, w)),
                        covariance=np.zeros(36)))
                rows.append((f"/robot_{i + 1}/odom", "nav_msgs/msg/Odometry", tk, msg))
            elif kind == "pose":
                msg = T["geometry_msgs/msg/PoseStamped"](header=header(tk, "world"), pose=p)
                rows.append((f"/mocap/robot_{i + 1}/pose", "geometry_msgs/msg/PoseStamped", tk,
                             msg))
            else:
                tfs.append(T["geometry_msgs/msg/TransformStamped"](
                    header=header(tk), child_frame_id=f"robot_{i + 1}/base_link",
                    transform=T["geometry_msgs/msg/Transform"](
                        translation=T["geometry_msgs/msg/Vector3"](x[k, i], y[k, i], 0.0),
                        rotation=p.orientation)))
        if kind == "tf":
            rows.append(("/tf", "tf2_msgs/msg/TFMessage", tk,
                         T["tf2_msgs/msg/TFMessage"](transforms=tfs)))
    if mutate is not None:
        rows = mutate(rows)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as bag:
        conns = {}
        for topic, msgtype, tk, msg in rows:
            if topic not in conns:
                conns[topic] = bag.add_connection(topic, msgtype, typestore=TS)
            bag.write(conns[topic], int(round(tk * 1e9)), TS.serialize_cdr(msg, msgtype))
    return path, (t, x, y, th, v, w)


@pytest.mark.parametrize("kind", ["odom", "pose", "tf"])
def test_poses_from_odometry_posestamped_and_tf(tmp_path, kind):
    from phalanx.io.bags import read_tracks, resample

    bag, (t, x, y, th, v, w) = write_bag(tmp_path / "b", kind)
    tracks = read_tracks(bag)
    assert tracks.robots == [f"robot_{i}" for i in range(1, 7)] or tracks.robots == [
        f"mocap/robot_{i}" for i in range(1, 7)]
    rs = resample(tracks)
    assert rs.period == pytest.approx(0.05)
    np.testing.assert_allclose(rs.plant[:, :, 0], x[: len(rs.t)], atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (rs.plant[:, :, 2] - th[: len(rs.t)]))), 0,
                               atol=1e-9)
    # velocities: Odometry's own, else central differences of the poses along the heading
    # (second order: the chord of the arc, v (1 - (w h)^2 / 6))
    inner = slice(1, -1)
    tol = 1e-9 if kind == "odom" else 1e-3
    np.testing.assert_allclose(rs.plant[inner, :, 3], v, atol=tol)
    np.testing.assert_allclose(rs.plant[inner, :, 4], w, atol=tol)


def test_gaps_are_reported_not_hidden(tmp_path, capsys):
    def gap(rows):  # robot 2 misses 1 s
        return [r for r in rows if not (r[0] == "/robot_2/odom" and 1.0 < r[2] < 2.0)]

    bag, _ = write_bag(tmp_path / "b", mutate=gap)
    sc = tmp_path / "sc.toml"
    sc.write_text(SCENARIO)
    out = tmp_path / "out"
    code, _, err = cli(capsys, "import-bag", bag, "--formation", "hexagon", "--out", out, "-q")
    assert code == 0, err
    assert "warning: /robot_2/odom: no message for 1.0" in err
    assert "times its median interval 0.0500 s" in err
    got = json.loads((out / "metrics.json").read_text())
    assert got["bag_gaps"] == 1
    from phalanx import load_result

    gaps = json.loads(load_result(out / "result.nc").dataset.attrs["bag_gaps"])
    assert len(gaps) == 1 and "robot_2" in gaps[0]


def _no_odom(rows):
    return [r for r in rows if r[0] != "/robot_1/odom"] + [
        ("/status", "std_msgs/msg/String", 0.0, T["std_msgs/msg/String"](data="x"))]


def _swap(rows):  # robot 4's 10th and 11th messages swapped in stamp
    idx = [k for k, r in enumerate(rows) if r[0] == "/robot_4/odom"]
    a, b = idx[10], idx[11]
    rows[a], rows[b] = (rows[a][0], rows[a][1], rows[a][2], rows[b][3]), (
        rows[b][0], rows[b][1], rows[b][2], rows[a][3])
    return rows


def _dup(rows):
    idx = [k for k, r in enumerate(rows) if r[0] == "/robot_5/odom"]
    rows.insert(idx[7] + 1, rows[idx[7]])
    return rows


def _nan(rows):
    idx = [k for k, r in enumerate(rows) if r[0] == "/robot_2/odom"]
    msg = rows[idx[3]][3]
    msg.pose.pose.position.x = float("nan")
    return rows


def _cmd_some(rows):
    out = list(rows)
    for r in rows:
        if r[0].endswith("/odom") and r[0] != "/robot_3/odom":
            out.append((r[0].replace("odom", "cmd_vel"), "geometry_msgs/msg/Twist", r[2],
                        T["geometry_msgs/msg/Twist"](
                            linear=T["geometry_msgs/msg/Vector3"](0.1, 0.0, 0.0),
                            angular=T["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0))))
    return out


BAD = [
    # (what, mutate, n robots in the bag, formation, expected part of the one line)
    ("no usable topics", lambda rows: [("/status", "std_msgs/msg/String", 0.0,
                                        T["std_msgs/msg/String"](data="x"))], 6, "hexagon",
     "no pose topic"),
    ("unsorted stamps", _swap, 6, "hexagon", "/robot_4/odom: message 11 is stamped before "
                                             "message 10"),
    ("duplicated stamps", _dup, 6, "hexagon", "/robot_5/odom: message 8 repeats the stamp of "
                                              "message 7"),
    ("NaN pose", _nan, 6, "hexagon", "/robot_2/odom: message 3 has a non-finite pose"),
    ("robot missing from a topic", _cmd_some, 6, "hexagon",
     "robot robot_3 (/robot_3/odom) has no command topic"),
    ("count mismatch", None, 5, "SCENARIO", "robots.count = 6 but the bag has 5 robots"),
]


@pytest.mark.parametrize("what,mutate,n,formation,expect", BAD, ids=[b[0] for b in BAD])
def test_bad_bags_are_refused_in_one_line_and_nothing_is_written(tmp_path, capsys, what, mutate,
                                                                 n, formation, expect):
    bag, _ = write_bag(tmp_path / "b", n=n, mutate=mutate)
    if formation == "SCENARIO":
        formation = tmp_path / "sc.toml"
        formation.write_text(SCENARIO)
    out = tmp_path / "out"
    code, stdout, err = cli(capsys, "import-bag", bag, "--formation", formation, "--out", out)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0] and "Traceback" not in err, err
    assert lines[0].count(":") >= 2  # names the topic or option, then the fix
    assert not out.exists()
    assert not list(tmp_path.glob(".out*"))  # nothing half-written beside it either


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_a_corrupt_bag_is_refused_in_one_line(tmp_path, capsys, damage):
    bag, _ = write_bag(tmp_path / "b")
    f = next(bag.glob("*.mcap"))
    data = f.read_bytes()
    f.write_bytes(b"not a bag at all" * 10 if damage == "garbage" else data[: len(data) // 2])
    out = tmp_path / "out"
    code, _, err = cli(capsys, "import-bag", bag, "--formation", "hexagon", "--out", out)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert str(bag) in err and "Traceback" not in err
    assert not out.exists()


def test_export_refuses_an_existing_folder_and_a_bad_namespace(run, capsys, tmp_path):
    d, _, _ = run
    code, _, err = cli(capsys, "export-bag", d / "result.nc", d / "bag_mcap")
    assert code == 2 and "exists already" in err and len(err.strip().splitlines()) == 1
    code, _, err = cli(capsys, "export-bag", d / "result.nc", tmp_path / "x", "--namespace",
                       "robot")
    assert code == 2 and "put {i}" in err
    assert not (tmp_path / "x").exists()
