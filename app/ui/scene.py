"""Two pool segments as one saved viser scene: the robot drawn from the MuJoCo model itself, each
segment replayed from its stored qpos through ``mj_forward``, in two lanes on one timeline.

What a person sees (like the two tracked videos of a preference-labelling page, in one 3D scene):
the lanes side by side across the view, LEFT on the left, seen from the robots' side (-y) as
MuJoCo's planar robots are meant to be seen, each robot in its lane's colour on a dark floor under
a white sky. Each lane tracks its own robot: the root body stays over the lane's centre and the
floor's ruler (a tick every half metre, a number every metre, "start" where the segment began)
scrolls back under it, so a robot fills its half of the view however far it runs, and how far it
got is read off the ruler.

Scene graph (names are what the page and its tests look for)::

    /light/fill, /light/key     an even fill and a key light from the camera's side (``_stage``)
    /left, /right               one lane each, centred at x = -/+ ``Framing.centre``
    /<lane>/label               "LEFT" / "RIGHT" over the lane
    /<lane>/floor/<geom>        the model's world planes as this lane's floor (static: a plane looks
                                the same wherever the robot is)
    /<lane>/ground              the rest of the world, scrolling: at -root x every step
    /<lane>/ground/<geom>       the model's other world-body geoms, as they are
    /<lane>/ground/m<k>         the ruler's tick at k/2 m from the start (/t<k>: its number),
                                shown only while it is over the floor (not in ``node_names``: how
                                many depends on the pair)
    /<lane>/<body>              one frame per MuJoCo body, posed from xpos / xquat every step, x
                                relative to the root body's
    /<lane>/<body>/<geom>       one node per geom of that body at its local pose (box, sphere,
                                cylinder, capsule, ellipsoid, mesh); colour = the lane's colour

A recording is made under ``SceneRenderer.lock`` on one ViserServer (bound to 127.0.0.1 on a free
port, never shared, used only for its scene serialiser): viser's scene is process-global state.
"""

from __future__ import annotations

import contextlib
import io
import math
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

import mujoco
import numpy as np
from sqlmodel import Session

from curripo_core.atomic import atomic_write_bytes

from ..store import ArtifactMissing, fetch, key_of, publish


@dataclass(frozen=True)
class Lane:
    colour: str  # the colour's name, as the page's text says it
    rgb: tuple[int, int, int]

    @property
    def css(self) -> str:
        return "rgb({}, {}, {})".format(*self.rgb)


LANES = {"left": Lane("blue", (40, 110, 235)), "right": Lane("orange", (245, 135, 20))}
"""The one definition of each lane's colour: the robot is drawn in it, and the page's legend,
buttons and text take it from here (``routes.label_page``), so the words and the drawing agree."""
FLOOR_RGB = (62, 66, 74)
"""Dark slate: both lane colours stand out on it, and on the white sky (the client's background)."""
TICK_RGB = (205, 210, 218)
START_RGB = (255, 255, 255)
FLOOR_DEPTH = 0.9
"""How deep (y) each lane's floor is; HalfCheetah and Hopper are planar (y = 0)."""
TICK = 0.5
"""The ruler: a tick every half metre, a number every metre."""
LANE_GAP = 0.3
"""Sky between the two floors, so each lane reads as its own."""
ASPECT = 2.2
"""The view's width / height the camera is framed for; the page keeps its scene at least this wide
(``label.html``), so both lanes are always in view."""
FOV = 0.45
"""Vertical field of view (radians): narrow, so the side view is nearly undistorted."""
ELEVATION = math.radians(14)
"""The camera looks down this much, enough to see the floor and its ruler."""
MIN_SECONDS = 1.25
"""A segment plays back in at least this long: HalfCheetah's 25 steps (1.25 s) at real time, Hopper's
(0.2 s) in 0.16x slow motion."""
HOLD_S = 0.6
"""The last pose stays this long before the loop restarts."""
LAYOUT = 2
"""Bumped whenever a recording would come out differently (the cache keeps them under ``v<LAYOUT>/``,
so a service upgraded in place does not go on serving the old drawing). 2: lane colours, tracked
lanes side by side, the ruler."""


@dataclass(frozen=True)
class Playback:
    step_s: float  # recording seconds per env step
    slowdown: float  # real time / playback time (1 = real time)


SceneSpeed = Literal["0.25", "0.5", "1", "2", "4"]
SPEEDS: tuple[str, ...] = get_args(SceneSpeed)
"""The label page's playback speeds, times the task's own (real time, or Hopper's slow motion): a person's choice
is part of the recording (viser's own speed menu is the player's and starts at 1x on every pair)."""


def playback(dt: float, length: int, speed: float = 1.0) -> Playback:
    """At ``speed`` 1: real time, or slower so that a segment lasts MIN_SECONDS; ``speed`` times that."""
    if not speed > 0:
        raise ValueError(f"playback speed must be > 0, got {speed}")
    step_s = max(dt, MIN_SECONDS / max(length, 1)) / speed
    return Playback(step_s=step_s, slowdown=dt / step_s)


def _name(model, kind, i: int, fallback: str) -> str:
    n = mujoco.mj_id2name(model, kind, i)
    return (n or f"{fallback}{i}").replace("/", "_")


def _corners(model, data, g: int) -> np.ndarray:
    """The 8 corners of geom g's bounding box (MuJoCo's geom_aabb, in the geom's frame), in world."""
    c, h = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)
    return data.geom_xpos[g] + (c + signs * h) @ data.geom_xmat[g].reshape(3, 3).T


@dataclass(frozen=True)
class Framing:
    """Where the lanes go and where the camera looks, from the model's size (so the page can have the
    camera before the pair's scene is recorded)."""

    half_width: float  # each lane's floor reaches this far either side of the tracked root (x)
    centre: float  # the lanes' centres: x = -centre (left), +centre (right)
    top: float  # the view shows z from -0.15 m up to this
    camera: dict[str, Any]  # position, look_at, up, fov: the page's initialCamera* parameters


def framing(model) -> Framing:
    """The robot's extent at its rest pose (qpos0) with room for a running gait (legs reach out,
    the torso pitches), both lanes side by side, the camera at -y framing them for ``ASPECT``."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    pts = [_corners(model, data, g) for g in range(model.ngeom) if model.geom_bodyid[g] != 0]
    if not pts:
        raise ValueError("the model has no robot: every geom is on the world body")
    p = np.concatenate(pts)
    reach = float(np.abs(p[:, 0] - data.xpos[1][0]).max())
    top = 1.1 * float(p[:, 2].max()) + 0.15
    bottom = -0.15
    # the lanes fill the width the height leaves (a tall robot gets wide floors)
    half = max(reach + 0.2, (ASPECT * (top - bottom) / 2 - LANE_GAP / 2) / 2)
    centre = half + LANE_GAP / 2
    half_w, half_h = 1.06 * (centre + half), 1.14 * (top - bottom) / 2  # room for the lanes' names on top
    t = math.tan(FOV / 2)
    dist = max(half_w / (ASPECT * t), half_h / t)
    # the view's bottom edge just under the floor: the room a wide view leaves goes above the robots
    look = (0.0, 0.0, bottom + dist * t / 1.14)
    dist += FLOOR_DEPTH / 2  # from the floor's front edge, not its middle
    pos = (0.0, -dist * math.cos(ELEVATION), look[2] + dist * math.sin(ELEVATION))
    cam = {"position": pos, "look_at": look, "up": (0.0, 0.0, 1.0), "fov": FOV}
    return Framing(half_width=half, centre=centre, top=top, camera=cam)


def node_names(model) -> list[str]:
    """Every scene node a pair recording holds for this model, whatever the pair (its geoms in both
    lanes, each lane's floor and ground); the ruler's marks come on top."""
    out = ["/light/fill", "/light/key"]
    for lane in LANES:
        out += [f"/{lane}", f"/{lane}/label", f"/{lane}/floor", f"/{lane}/ground"]
        for g in range(model.ngeom):
            if model.geom_bodyid[g] == 0:
                part = "floor" if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE else "ground"
                out.append(f"/{lane}/{part}/{_name(model, mujoco.mjtObj.mjOBJ_GEOM, g, 'geom')}")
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
    if t == G.mjGEOM_BOX:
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


def _stage(server) -> None:
    """Light that keeps the colours as drawn. The client's defaults (its built-in "city" environment
    map on top of its default lights) wash them out to near-white: the map goes, the default lights
    (from above, with the floor's shadows) stay, and an even fill plus a key light from the camera's
    side light what the camera sees. The client's own white background is the sky: a background
    image would flash black each time the recording loops, and so would toggling the default lights."""
    scene = server.scene
    scene.configure_environment_map(None, environment_intensity=0.0)
    scene.configure_default_lights(enabled=True, cast_shadow=True)
    scene.add_light_ambient("/light/fill", intensity=0.9)
    scene.add_light_directional("/light/key", intensity=1.2, cast_shadow=False, position=(-1.0, -4.0, 2.0))


def record_pair(server, model, dt: float, qpos_a: np.ndarray, qpos_b: np.ndarray, speed: float = 1.0) -> bytes:
    """The two segments (T, nq) as one .viser recording (left = a, right = b), at ``speed`` times the
    page's default playback (:func:`playback`). Call under the lock."""
    if qpos_a.shape != qpos_b.shape or qpos_a.ndim != 2 or qpos_a.shape[1] != model.nq:
        raise ValueError(f"segments must both be (T, {model.nq}) qpos, got {qpos_a.shape} and {qpos_b.shape}")
    pb = playback(dt, len(qpos_a), speed)
    fr = framing(model)
    scene = server.scene
    scene.reset()
    server.gui.configure_theme(show_share_button=False, show_logo=False)
    rec = server.get_scene_serializer()
    _stage(server)
    data = mujoco.MjData(model)
    gname = [_name(model, mujoco.mjtObj.mjOBJ_GEOM, g, "geom") for g in range(model.ngeom)]
    bname = [_name(model, mujoco.mjtObj.mjOBJ_BODY, b, "body") for b in range(model.nbody)]
    T = len(qpos_a)
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # lane -> xpos (T, nbody, 3) with x from the root, xquat
    roots: dict[str, np.ndarray] = {}  # lane -> the root body's x per step
    for lane, qpos in zip(LANES, (qpos_a, qpos_b)):
        xpos, xquat = np.zeros((T, model.nbody, 3)), np.zeros((T, model.nbody, 4))
        for t in range(T):
            data.qpos[:] = qpos[t]
            mujoco.mj_forward(model, data)
            xpos[t], xquat[t] = data.xpos, data.xquat
        roots[lane] = xpos[:, 1, 0].copy()
        xpos[:, :, 0] -= roots[lane][:, None]
        poses[lane] = (xpos, xquat)
    show = fr.half_width - 0.03  # a mark is shown while it is over the floor
    bodies: dict[str, list] = {}
    ruler: dict[str, list[tuple[float, list]]] = {}  # lane -> (mark's distance from the start, its nodes)
    grounds = {}
    for (lane, spec), x in zip(LANES.items(), (-fr.centre, fr.centre)):
        root, (xpos, xquat) = roots[lane], poses[lane]
        scene.add_frame(f"/{lane}", show_axes=False, position=(x, 0.0, 0.0))
        scene.add_label(
            f"/{lane}/label",
            f"{lane.upper()} ({spec.colour})",
            position=(0.0, 0.0, fr.top),
            anchor="bottom-center",
            font_screen_scale=1.5,
        )
        scene.add_frame(f"/{lane}/floor", show_axes=False)
        grounds[lane] = scene.add_frame(f"/{lane}/ground", show_axes=False, position=(-float(root[0]), 0.0, 0.0))
        z0 = 0.0
        for g in range(model.ngeom):
            if model.geom_bodyid[g] != 0:
                continue
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
                z0 = float(model.geom_pos[g][2])
                scene.add_box(
                    f"/{lane}/floor/{gname[g]}",
                    color=FLOOR_RGB,
                    dimensions=(2 * fr.half_width, FLOOR_DEPTH, 0.04),
                    position=(0.0, 0.0, z0 - 0.02),
                    flat_shading=False,
                )
            else:
                rgb = tuple(int(255 * c) for c in model.geom_rgba[g][:3])
                _add_geom(scene, f"/{lane}/ground/{gname[g]}", model, g, rgb, model.geom_pos[g], model.geom_quat[g])
        d = root - root[0]  # how far the robot has gone
        marks = []
        for k in range(math.floor((d.min() - fr.half_width) / TICK), math.ceil((d.max() + fr.half_width) / TICK) + 1):
            m = k * TICK
            vis = bool(abs(m - d[0]) <= show)
            at = (float(root[0]) + m, 0.0, z0 + 0.003)
            nodes = [
                scene.add_box(
                    f"/{lane}/ground/m{k}",
                    color=START_RGB if k == 0 else TICK_RGB,
                    dimensions=(0.05 if k == 0 else (0.03 if k % 2 == 0 else 0.015), FLOOR_DEPTH, 0.002),
                    position=at,
                    visible=vis,
                    cast_shadow=False,
                    receive_shadow=False,
                )
            ]
            if k % 2 == 0:
                nodes.append(
                    scene.add_label(
                        f"/{lane}/ground/t{k}",
                        "start" if k == 0 else f"{m:g} m",
                        position=(at[0], -FLOOR_DEPTH / 2, z0),
                        anchor="top-center",
                        font_size_mode="screen",
                        font_screen_scale=1.2,
                        visible=vis,
                    )
                )
            marks.append((m, nodes))
        ruler[lane] = marks
        bodies[lane] = [
            scene.add_frame(f"/{lane}/{bname[b]}", show_axes=False, position=xpos[0, b], wxyz=xquat[0, b])
            for b in range(1, model.nbody)
        ]
        for g in range(model.ngeom):
            b = model.geom_bodyid[g]
            if b != 0:
                _add_geom(
                    scene, f"/{lane}/{bname[b]}/{gname[g]}", model, g, spec.rgb, model.geom_pos[g], model.geom_quat[g]
                )
    cam = fr.camera
    server.initial_camera.position = cam["position"]
    server.initial_camera.look_at = cam["look_at"]
    server.initial_camera.up = cam["up"]
    server.initial_camera.fov = cam["fov"]
    for t in range(T):
        with server.atomic():
            for lane in LANES:
                root, (xpos, xquat) = roots[lane], poses[lane]
                grounds[lane].position = (-float(root[t]), 0.0, 0.0)
                for b, h in enumerate(bodies[lane], start=1):
                    h.position = xpos[t, b]
                    h.wxyz = xquat[t, b]
                for m, nodes in ruler[lane]:
                    vis = bool(abs(m - (root[t] - root[0])) <= show)
                    for n in nodes:
                        n.visible = vis
        rec.insert_sleep(pb.step_s)
    rec.insert_sleep(HOLD_S)
    return rec.serialize()


class SceneRenderer:
    """Pair recordings on demand, cached on disk (``<dir>/v<LAYOUT>/<key>.viser``), one at a time. With
    ``engine`` and ``settings`` (``cache_dir`` under their artifact directory) the cache is the artifact store's:
    a recording another replica made is fetched instead of made again, and one made here is published."""

    def __init__(self, cache_dir: Path, engine=None, settings=None):
        self.cache_dir = Path(cache_dir)
        self.engine, self.settings = engine, settings
        self.lock = threading.RLock()  # viser's scene is shared state: one recording at a time
        self._server = None
        self._models: dict[str, mujoco.MjModel] = {}

    def _viser(self):
        if self._server is None:
            import viser

            # loopback, a free port: nobody is meant to connect; only its serialiser is used. Its banner
            # (printed whatever `verbose` says) would send people to that internal port: kept off the console
            with contextlib.redirect_stdout(io.StringIO()):
                self._server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        return self._server

    def model(self, task) -> mujoco.MjModel:
        from curripo_core.tasks import load_model

        if task.name not in self._models:
            self._models[task.name] = load_model(task.env)
        return self._models[task.name]

    def path_of(self, key: str, speed: str = "1") -> Path:
        """Where the recording of ``key`` at ``speed`` (one of SPEEDS) is (or will be) cached."""
        if speed not in SPEEDS:
            raise ValueError(f"playback speed must be one of {SPEEDS}, got {speed!r}")
        return self.cache_dir / f"v{LAYOUT}" / (f"{key}.viser" if speed == "1" else f"{key}@{speed}x.viser")

    def cached(self, key: str, speed: str = "1") -> Path | None:
        """The recording of ``key`` at ``speed`` if it was made, here or by another replica (blocking: a worker
        thread); None if it must be made."""
        path = self.path_of(key, speed)
        return path if path.exists() or self._fetched(path) else None

    def pair(self, task, key: str, qpos_a: np.ndarray, qpos_b: np.ndarray, speed: str = "1") -> Path:
        path = self.path_of(key, speed)
        if path.exists():
            return path
        with self.lock:
            if path.exists() or self._fetched(path):
                return path
            model = self.model(task)
            dt = float(model.opt.timestep) * task.env.frame_skip
            blob = self._record(model, dt, qpos_a, qpos_b, float(speed))
            atomic_write_bytes(path, blob)
            self._publish(path)
        return path

    def _fetched(self, path: Path) -> bool:
        """Whether the store had this recording (another replica made it): then it is here now."""
        if self.engine is None:
            return False
        try:
            fetch(self.engine, self.settings, key_of(self.settings, path))
        except ArtifactMissing:
            return False
        return True

    def _publish(self, path: Path) -> None:
        if self.engine is None:
            return
        with Session(self.engine) as s:
            publish(s, self.settings, path)
            s.commit()

    def _record(self, model, dt: float, qpos_a: np.ndarray, qpos_b: np.ndarray, speed: float = 1.0) -> bytes:
        """One recording, under the lock (reentrant: ``pair`` holds it across its cache check)."""
        with self.lock:
            return record_pair(self._viser(), model, dt, qpos_a, qpos_b, speed)

    def close(self) -> None:
        if self._server is not None:
            with contextlib.redirect_stdout(io.StringIO()):  # its "(viser) Server stopped"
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
