"""Pair scenes without a browser: every geom type of a MuJoCo model becomes its viser node in its lane's
colour, each lane tracks its robot over a scrolling ruler, the camera has both lanes in view, and the
recording reads back (app/ui/scene.py)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from app.ui.scene import (
    ASPECT,
    FLOOR_RGB,
    HOLD_S,
    LANE_GAP,
    LANES,
    LAYOUT,
    TICK,
    SceneRenderer,
    decode,
    framing,
    node_names,
    playback,
)
from curripo_core.tasks import get_task, load_model

XML = """
<mujoco>
  <asset><mesh name="tet" vertex="0 0 0  .2 0 0  0 .2 0  0 0 .2"/></asset>
  <worldbody>
    <geom name="ground" type="plane" size="5 5 .1"/>
    <body name="root" pos="0 0 1">
      <joint name="slide_x" type="slide" axis="1 0 0"/>
      <joint name="hinge" type="hinge" axis="0 1 0"/>
      <geom name="b" type="box" size=".1 .2 .3"/>
      <geom name="s" type="sphere" size=".1" pos=".3 0 0"/>
      <geom name="c" type="cylinder" size=".05 .2" pos="-.3 0 0"/>
      <geom name="k" type="capsule" fromto="0 0 0  0 0 .4" size=".04"/>
      <body name="child" pos="0 0 -.4">
        <joint name="knee" type="hinge" axis="0 1 0"/>
        <geom name="e" type="ellipsoid" size=".1 .05 .2"/>
        <geom name="m" type="mesh" mesh="tet"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def first_messages(blob: bytes) -> dict[str, dict]:
    """Each node's creating message (its first; later ones move or show it)."""
    out: dict[str, dict] = {}
    for _, m in decode(blob)["messages"]:
        if isinstance(m, dict) and "name" in m:
            out.setdefault(m["name"], m)
    return out


def updates(blob: bytes, kind: str, name: str) -> list[tuple[float, dict]]:
    """(time, message) of every ``kind`` message to node ``name``, in order."""
    return [(t, m) for t, m in decode(blob)["messages"] if m.get("type") == kind and m.get("name") == name]


def names_by_type(blob: bytes) -> dict[str, str]:
    """Each node's creating message type (its first message; later ones move or show it)."""
    out: dict[str, str] = {}
    for _, m in decode(blob)["messages"]:
        if isinstance(m, dict) and "name" in m:
            out.setdefault(m["name"], m["type"])
    return out


@pytest.fixture(scope="module")
def renderer(tmp_path_factory):
    r = SceneRenderer(tmp_path_factory.mktemp("scenes"))
    yield r
    r.close()


def test_every_geom_type_becomes_its_node_in_both_lanes(renderer):
    model = mujoco.MjModel.from_xml_string(XML)
    T = 10
    qa = np.zeros((T, model.nq))
    qa[:, 0] = np.linspace(2.0, 3.0, T)  # starts at x = 2: moved to the common start
    qa[:, 2] = np.linspace(0, 1, T)
    qb = np.zeros((T, model.nq))
    qb[:, 1] = np.linspace(0, -0.5, T)
    blob = renderer._record(model, 0.05, qa, qb)
    got = names_by_type(blob)
    assert set(node_names(model)) <= set(got)
    kinds = {
        "b": "BoxMessage",
        "s": "IcosphereMessage",
        "c": "CylinderMessage",
        "k": "MeshMessage",
        "e": "MeshMessage",
        "m": "MeshMessage",
    }
    for lane in ("left", "right"):
        for g, kind in kinds.items():
            body = "child" if g in "em" else "root"
            assert got[f"/{lane}/{body}/{g}"] == kind
    first = first_messages(blob)
    # each robot in its lane's colour, on a floor of another
    for lane, spec in LANES.items():
        assert first[f"/{lane}/floor/ground"]["type"] == "BoxMessage"
        assert tuple(first[f"/{lane}/floor/ground"]["props"]["color"]) == FLOOR_RGB
        for g in kinds:
            body = "child" if g in "em" else "root"
            assert tuple(first[f"/{lane}/{body}/{g}"]["props"]["color"]) == spec.rgb
    assert LANES["left"].rgb != LANES["right"].rgb
    # no environment map (the client's default one washes the colours out)
    env = [m for _, m in decode(blob)["messages"] if m.get("type") == "EnvironmentMapMessage"]
    assert env and env[-1]["hdri_data"] is None
    # the lanes side by side across the view (LEFT at -x), their floors apart
    fr = framing(model)
    pos = {lane: updates(blob, "SetPositionMessage", f"/{lane}")[0][1]["position"] for lane in LANES}
    assert pos["left"] == pytest.approx([-fr.centre, 0.0, 0.0]) and pos["right"] == pytest.approx([fr.centre, 0, 0])
    assert fr.centre - fr.half_width == pytest.approx(LANE_GAP / 2)
    # each lane tracks its robot: the root body stays over the lane's centre while its ground scrolls back
    for lane, q, turning in (("left", qa, "child"), ("right", qb, "root")):
        root = [m["position"] for _, m in updates(blob, "SetPositionMessage", f"/{lane}/root")]
        assert root and all(p[0] == pytest.approx(0.0, abs=1e-9) for p in root)  # unchanged, so sent once
        # (a node at the origin that never moves is sent no position at all)
        ground = [m["position"][0] for _, m in updates(blob, "SetPositionMessage", f"/{lane}/ground")] or [0.0]
        assert ground[0] == pytest.approx(-q[0, 0]) and ground[-1] == pytest.approx(-q[-1, 0])
        assert len(ground) >= (T if q[-1, 0] != q[0, 0] else 1)  # scrolls every step while the robot moves
        assert len(updates(blob, "SetOrientationMessage", f"/{lane}/{turning}")) >= T - 1  # turns every step
    # the ruler: a tick every TICK m over the left robot's metre of travel, shown only over the floor
    ticks = {n: m for n, m in first.items() if n.startswith("/left/ground/m")}
    assert all(m["type"] == "BoxMessage" for m in ticks.values())
    xs = sorted(updates(blob, "SetPositionMessage", n)[0][1]["position"][0] - qa[0, 0] for n in ticks)
    assert xs == pytest.approx([k * TICK for k in range(round(xs[0] / TICK), round(xs[-1] / TICK) + 1)])
    assert xs[0] <= -fr.half_width + TICK and xs[-1] >= 1.0 + fr.half_width - TICK
    assert first["/left/ground/t0"]["props"]["text"] == "start" and first["/left/ground/t2"]["props"]["text"] == "1 m"

    # a tick ahead of the floor at the start comes over it as the robot runs its metre; one behind goes
    def shown(k: int) -> list[bool]:
        return [m["visible"] for _, m in updates(blob, "SetSceneNodeVisibilityMessage", f"/left/ground/m{k}")]

    ahead, behind = int(np.floor((1.0 + fr.half_width - 0.05) / TICK)), int(np.ceil(-fr.half_width / TICK))
    assert ahead * TICK > fr.half_width and shown(ahead)[0] is False and shown(ahead)[-1] is True
    assert shown(behind) and shown(behind)[-1] is False
    assert decode(blob)["durationSeconds"] == pytest.approx(T * playback(0.05, T).step_s + HOLD_S)
    with pytest.raises(ValueError, match="qpos"):
        renderer._record(model, 0.05, qa, qb[:, :1])


def test_task_models_and_slow_motion_for_hopper(renderer):
    hc, hop = get_task("hc-1d"), get_task("h-1d")
    for task, body in ((hc, "torso"), (hop, "torso")):
        names = node_names(load_model(task.env))
        assert {f"/left/{body}", f"/right/{body}", "/left/floor/floor", "/right/floor/floor"} <= set(names)
    assert playback(0.05, 25).slowdown == pytest.approx(1.0)  # HalfCheetah: real time
    assert playback(0.008, 25).slowdown < 0.2  # Hopper: 25 steps are 0.2 s, played over 1.25 s


def test_hopper_pair_records_in_slow_motion(renderer):
    task = get_task("h-1d")
    model = renderer.model(task)
    qa = np.tile(model.qpos0, (25, 1))
    qa[:, 0] = np.linspace(0, 0.3, 25)  # 0.2 s of hopping forward
    path = renderer.pair(task, "hop/0-1", qa, qa[::-1].copy())
    d = decode(path.read_bytes())
    assert set(node_names(model)) <= set(names_by_type(path.read_bytes()))
    assert d["durationSeconds"] == pytest.approx(25 * playback(0.008, 25).step_s + HOLD_S)  # 1.25 s, not 0.2 s


def test_pair_is_cached_on_disk(renderer):
    task = get_task("hc-1d")
    model = renderer.model(task)
    q = np.tile(model.qpos0, (25, 1))
    p1 = renderer.pair(task, "k/1-2", q, q)
    mtime = p1.stat().st_mtime_ns
    assert renderer.pair(task, "k/1-2", q, q) == p1 and p1.stat().st_mtime_ns == mtime
    assert p1.parent.parent.name == f"v{LAYOUT}"  # a new drawing is not served from an old cache
    assert set(node_names(model)) <= set(names_by_type(p1.read_bytes()))


def _ndc(cam: dict, aspect: float, points: np.ndarray) -> np.ndarray:
    """Points (N, 3) in normalised device coordinates of the page's camera: in view iff |x|, |y| <= 1."""
    eye, at, up = (np.asarray(cam[k], float) for k in ("position", "look_at", "up"))
    f = (at - eye) / np.linalg.norm(at - eye)
    r = np.cross(f, up) / np.linalg.norm(np.cross(f, up))
    u = np.cross(r, f)
    rel = points - eye
    depth = rel @ f
    assert (depth > 0).all()
    t = np.tan(cam["fov"] / 2)
    return np.stack([(rel @ r) / (depth * t * aspect), (rel @ u) / (depth * t)], axis=1)


@pytest.mark.parametrize("task_name", ["hc-1d", "h-1d"])
def test_camera_has_both_robots_in_view_and_filling_it(task_name):
    """At the rest pose, over a bent gait's reach: both lanes' floors and robots lie inside the view the
    page shows (at its least width / height), and each robot spans a good part of it."""
    model = load_model(get_task(task_name).env)
    fr = framing(model)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for x in (-fr.centre, fr.centre):
        floor = np.array([[x + sx * fr.half_width, sy * 0.45, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
        assert (np.abs(_ndc(fr.camera, ASPECT, floor)) <= 1).all()
        robot = []
        for g in range(model.ngeom):
            if model.geom_bodyid[g] != 0:
                c, h = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
                corners = c + np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)]) * h
                robot.append(data.geom_xpos[g] + corners @ data.geom_xmat[g].reshape(3, 3).T)
        pts = np.concatenate(robot) - [data.xpos[1][0] - x, 0, 0]
        ndc = _ndc(fr.camera, ASPECT, pts)
        assert (np.abs(ndc) <= 1).all()
        span = ndc.max(0) - ndc.min(0)  # of 2 (the whole view)
        assert span[0] >= 0.25 or span[1] >= 0.6, span  # HalfCheetah long, Hopper tall
    assert fr.camera["position"][1] < 0  # from the robots' side: LEFT (-x) is on the left


def test_a_pair_one_replica_recorded_is_fetched_by_another_from_the_artifact_store_not_recorded_again(
    renderer, db_url, data_dir, tmp_path
):
    """Two replicas (their own artifact directories, one database): the second finds the first's recording in
    the store (``cached``, then ``pair``) with the same bytes, and never starts a viser server of its own."""
    from conftest import make_settings

    from app.db import make_engine, upgrade

    upgrade(db_url)
    engine = make_engine(db_url)
    st = [make_settings(db_url, data_dir, tmp_path / n) for n in ("a", "b")]
    first = SceneRenderer(st[0].artifacts / "scenes", engine, st[0])
    first._server = renderer._viser()  # the module's server (one recording at a time: its lock is not shared)
    second = SceneRenderer(st[1].artifacts / "scenes", engine, st[1])
    task = get_task("hc-1d")
    q = np.tile(renderer.model(task).qpos0, (25, 1))
    try:
        assert second.cached("pool/1-2") is None
        with renderer.lock:
            made = first.pair(task, "pool/1-2", q, q)
        got = second.cached("pool/1-2")
        assert got is not None and got != made and got.read_bytes() == made.read_bytes()
        assert second.pair(task, "pool/1-2", q, q) == got and second._server is None  # fetched, not recorded
        assert second.cached("pool/1-2", "0.5") is None  # another speed is another recording
    finally:
        first._server = None  # the module's server stays the module's
        engine.dispose()
