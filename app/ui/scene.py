"""Two pool segments as one saved viser scene: the robot drawn from the MuJoCo model itself, each
segment replayed from its stored qpos through ``mj_forward``, in two lanes on one timeline.

Scene graph (names are what the page and its tests look for)::

    /floor                      the model's world-body geoms (the plane as a grid, anything else as is)
    /left, /right               one lane each, +y and -y of the direction of travel (+x)
    /<lane>/label               "LEFT" / "RIGHT" over the lane's start
    /<lane>/<body>              one frame per MuJoCo body, posed from xpos / xquat every step
    /<lane>/<body>/<geom>       one node per geom of that body at its local pose (box, sphere,
                                cylinder, capsule, ellipsoid, mesh); colour = the lane's colour

Each segment's root x at its first step is moved to 0, so both start side by side. A recording is
made under ``SceneRenderer.lock`` on one ViserServer (bound to 127.0.0.1 on a free port, never
shared, used only for its scene serialiser): viser's scene is process-global state.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

LANES = {"left": (1.0, (60, 120, 230)), "right": (-1.0, (240, 140, 40))}  # y offset, colour
"""Left of the direction of travel is +y: with the camera behind the robots, 'left' is on the left."""
LANE_GAP = 2.0
MIN_SECONDS = 1.25
"""A segment plays back in at least this long: HalfCheetah's 25 steps (1.25 s) at real time, Hopper's
(0.2 s) in 0.16x slow motion."""
CAMERA = {"position": (-1.9, -3.1, 1.5), "look_at": (1.3, 0.0, 0.25), "up": (0.0, 0.0, 1.0)}
"""Behind and to the right of the robots, looking along +x: the left lane (+y) is on the left."""
HOLD_S = 0.6
"""The last pose stays this long before the loop restarts."""


@dataclass(frozen=True)
class Playback:
    step_s: float  # recording seconds per env step
    slowdown: float  # real time / playback time (1 = real time)


def playback(dt: float, length: int) -> Playback:
    step_s = max(dt, MIN_SECONDS / max(length, 1))
    return Playback(step_s=step_s, slowdown=dt / step_s)


def _name(model, kind, i: int, fallback: str) -> str:
    n = mujoco.mj_id2name(model, kind, i)
    return (n or f"{fallback}{i}").replace("/", "_")


def node_names(model) -> list[str]:
    """Every scene node a pair recording holds for this model (its geoms in both lanes, the floor)."""
    out = ["/floor"]
    for g in range(model.ngeom):
        if model.geom_bodyid[g] == 0:
            out.append(f"/floor/{_name(model, mujoco.mjtObj.mjOBJ_GEOM, g, 'geom')}")
    for lane in LANES:
        out += [f"/{lane}", f"/{lane}/label"]
        for b in range(1, model.nbody):
            out.append(f"/{lane}/{_name(model, mujoco.mjtObj.mjOBJ_BODY, b, 'body')}")
        for g in range(model.ngeom):
            b = model.geom_bodyid[g]
            if b != 0:
                body = _name(model, mujoco.mjtObj.mjOBJ_BODY, b, "body")
                out.append(f"/{lane}/{body}/{_name(model, mujoco.mjtObj.mjOBJ_GEOM, g, 'geom')}")
    return out


def _sphere(radius, scale=(1.0, 1.0, 1.0)):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    return m.vertices * np.asarray(scale), m.faces


def _add_geom(scene, name: str, model, g: int, color, position, wxyz) -> None:
    """One MuJoCo geom as one viser node (sizes as MuJoCo defines them: half-extents, radii)."""
    import trimesh

    t, size = int(model.geom_type[g]), model.geom_size[g]
    pose = {"position": tuple(position), "wxyz": tuple(wxyz)}
    G = mujoco.mjtGeom
    if t == G.mjGEOM_PLANE:
        w = 2 * size[0] if size[0] > 0 else 40.0
        h = 2 * size[1] if size[1] > 0 else 40.0
        scene.add_grid(
            name,
            width=float(w),
            height=float(h),
            plane="xy",
            cell_size=0.5,
            section_size=2.0,
            plane_color=(235, 235, 228),
            plane_opacity=1.0,
            section_color=(170, 170, 170),
            **pose,
        )
    elif t == G.mjGEOM_BOX:
        scene.add_box(name, color=color, dimensions=tuple(2 * size), **pose)
    elif t == G.mjGEOM_SPHERE:
        scene.add_icosphere(name, radius=float(size[0]), color=color, **pose)
    elif t == G.mjGEOM_CYLINDER:  # axis local z, centred, as in MuJoCo
        scene.add_cylinder(name, radius=float(size[0]), height=float(2 * size[1]), color=color, **pose)
    elif t == G.mjGEOM_CAPSULE:  # viser has no capsule primitive: a trimesh capsule, axis z, centred
        m = trimesh.creation.capsule(height=float(2 * size[1]), radius=float(size[0]), count=[12, 12])
        scene.add_mesh_simple(name, vertices=m.vertices, faces=m.faces, color=color, **pose)
    elif t == G.mjGEOM_ELLIPSOID:
        v, f = _sphere(1.0, size)
        scene.add_mesh_simple(name, vertices=v, faces=f, color=color, **pose)
    elif t == G.mjGEOM_MESH:
        mid = model.geom_dataid[g]
        v0, nv = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        f0, nf = model.mesh_faceadr[mid], model.mesh_facenum[mid]
        scene.add_mesh_simple(
            name,
            vertices=model.mesh_vert[v0 : v0 + nv].copy(),
            faces=model.mesh_face[f0 : f0 + nf].copy(),
            color=color,
            **pose,
        )
    else:  # hfield, sdf: not in these tasks; still a node, so nothing of the model goes missing silently
        scene.add_box(name, color=color, dimensions=(0.05, 0.05, 0.05), **pose)


def record_pair(server, model, dt: float, qpos_a: np.ndarray, qpos_b: np.ndarray) -> bytes:
    """The two segments (T, nq) as one .viser recording (left = a, right = b). Call under the lock."""
    if qpos_a.shape != qpos_b.shape or qpos_a.ndim != 2 or qpos_a.shape[1] != model.nq:
        raise ValueError(f"segments must both be (T, {model.nq}) qpos, got {qpos_a.shape} and {qpos_b.shape}")
    pb = playback(dt, len(qpos_a))
    scene = server.scene
    scene.reset()
    server.gui.configure_theme(show_share_button=False, show_logo=False)
    rec = server.get_scene_serializer()
    data = mujoco.MjData(model)
    gname = [_name(model, mujoco.mjtObj.mjOBJ_GEOM, g, "geom") for g in range(model.ngeom)]
    bname = [_name(model, mujoco.mjtObj.mjOBJ_BODY, b, "body") for b in range(model.nbody)]
    scene.add_frame("/floor", show_axes=False)
    for g in range(model.ngeom):
        if model.geom_bodyid[g] == 0:
            _add_geom(
                scene,
                f"/floor/{gname[g]}",
                model,
                g,
                tuple(int(255 * c) for c in model.geom_rgba[g][:3]),
                model.geom_pos[g],
                model.geom_quat[g],
            )
    handles: dict[str, list] = {}
    for (lane, (side, color)), qpos in zip(LANES.items(), (qpos_a, qpos_b)):
        y = side * LANE_GAP / 2
        scene.add_frame(f"/{lane}", show_axes=False, position=(-float(qpos[0, 0]), y, 0.0))
        scene.add_label(
            f"/{lane}/label",
            lane.upper(),
            position=(float(qpos[0, 0]), 0.0, 1.1),
            anchor="bottom-center",
            font_screen_scale=1.4,
        )
        data.qpos[:] = qpos[0]
        mujoco.mj_forward(model, data)
        hs = []
        for b in range(1, model.nbody):
            hs.append(
                scene.add_frame(f"/{lane}/{bname[b]}", show_axes=False, position=data.xpos[b], wxyz=data.xquat[b])
            )
        for g in range(model.ngeom):
            b = model.geom_bodyid[g]
            if b != 0:
                _add_geom(
                    scene, f"/{lane}/{bname[b]}/{gname[g]}", model, g, color, model.geom_pos[g], model.geom_quat[g]
                )
        handles[lane] = hs
    server.initial_camera.position = CAMERA["position"]
    server.initial_camera.look_at = CAMERA["look_at"]
    for t in range(len(qpos_a)):
        with server.atomic():
            for lane, qpos in zip(LANES, (qpos_a, qpos_b)):
                data.qpos[:] = qpos[t]
                mujoco.mj_forward(model, data)
                for b, h in enumerate(handles[lane], start=1):
                    h.position = data.xpos[b].copy()
                    h.wxyz = data.xquat[b].copy()
        rec.insert_sleep(pb.step_s)
    rec.insert_sleep(HOLD_S)
    return rec.serialize()


class SceneRenderer:
    """Pair recordings on demand, cached on disk (``<dir>/<a>-<b>.viser``), one at a time."""

    def __init__(self, cache_dir: Path):
        self.cache_dir = Path(cache_dir)
        self.lock = threading.RLock()  # viser's scene is shared state: one recording at a time
        self._server = None
        self._models: dict[str, object] = {}

    def _viser(self):
        if self._server is None:
            import viser

            # loopback, a free port: nobody is meant to connect; only its serialiser is used
            self._server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        return self._server

    def model(self, task) -> object:
        from curripo_core.tasks import load_model

        if task.name not in self._models:
            self._models[task.name] = load_model(task.env)
        return self._models[task.name]

    def pair(self, task, key: str, qpos_a: np.ndarray, qpos_b: np.ndarray) -> Path:
        path = self.cache_dir / f"{key}.viser"
        if path.exists():
            return path
        with self.lock:
            if path.exists():
                return path
            model = self.model(task)
            blob = self._record(model, float(model.opt.timestep) * task.env.frame_skip, qpos_a, qpos_b)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_bytes(blob)
            tmp.replace(path)
        return path

    def _record(self, model, dt: float, qpos_a: np.ndarray, qpos_b: np.ndarray) -> bytes:
        """One recording, under the lock (reentrant: ``pair`` holds it across its cache check)."""
        with self.lock:
            return record_pair(self._viser(), model, dt, qpos_a, qpos_b)

    def close(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None


def decode(blob: bytes) -> dict:
    """A .viser recording's message list (for tests and tools): {durationSeconds, messages, ...}."""
    import msgspec
    import zstandard

    inner = int.from_bytes(blob[:8], "little")
    raw = zstandard.ZstdDecompressor().decompress(blob[8:], max_output_size=inner)
    n = int.from_bytes(raw[:8], "little")
    return msgspec.msgpack.decode(raw[8 : 8 + n])


def client_index() -> Path:
    """viser's browser client: one self-contained index.html inside the installed package."""
    import viser

    return Path(viser.__file__).parent / "client" / "build" / "index.html"
