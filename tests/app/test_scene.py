"""Pair scenes without a browser: every geom type of a MuJoCo model becomes its viser node, both lanes
move from the stored qpos, and the recording reads back (app/ui/scene.py)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from app.ui.scene import HOLD_S, SceneRenderer, decode, node_names, playback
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
    assert got["/floor/ground"] == "GridMessage"
    msgs = decode(blob)["messages"]
    # lanes aligned at their start: the left lane is shifted back by its first root x
    lane_pos = {}
    for _, m in msgs:
        if m.get("type") == "SetPositionMessage" and m["name"] in ("/left", "/right"):
            lane_pos.setdefault(m["name"], m["position"])
    assert lane_pos["/left"][0] == pytest.approx(-2.0) and lane_pos["/left"][1] > 0  # left of travel: +y
    assert lane_pos["/right"][0] == pytest.approx(0.0) and lane_pos["/right"][1] < 0
    moves = [m for t, m in msgs if m.get("type") == "SetPositionMessage" and m["name"].startswith("/left/root")]
    assert len(moves) >= T - 1  # the body moves every step
    assert decode(blob)["durationSeconds"] == pytest.approx(T * playback(0.05, T).step_s + HOLD_S)
    with pytest.raises(ValueError, match="qpos"):
        renderer._record(model, 0.05, qa, qb[:, :1])


def test_task_models_and_slow_motion_for_hopper(renderer):
    hc, hop = get_task("hc-1d"), get_task("h-1d")
    for task, body in ((hc, "torso"), (hop, "torso")):
        names = node_names(load_model(task.env))
        assert f"/left/{body}" in names and f"/right/{body}" in names and "/floor/floor" in names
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
    assert set(node_names(model)) <= set(names_by_type(p1.read_bytes()))
