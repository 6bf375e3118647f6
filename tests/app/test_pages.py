"""The comparison page and the dashboard as a person uses them: the real app served by uvicorn on
loopback (a SQLite file), a real headless Chromium (Debian's ``chromium``) driven by Playwright.
Screenshots go to test-output/screenshots/ (ignored); `make screenshots` copies them into docs/screenshots/,
on purpose, so a test run never rewrites tracked files."""

from __future__ import annotations

import colorsys
import io
import re
import shutil
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import httpx
import numpy as np
import pytest
from conftest import ADMIN, auth, live_server
from PIL import Image
from sqlmodel import Session, select

from app.executors import Executors
from app.jobs import work_loop
from app.main import create_app
from app.models import LabelSession, PairQuery
from app.pool_state import PoolState
from app.settings import Settings
from app.store import local
from app.ui.scene import LANES, node_names
from curripo_core.pool import build_pool
from curripo_core.traversal import TraversalConfig

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
SHOTS = Path(__file__).resolve().parents[2] / "test-output" / "screenshots"
"""Where the tests leave their screenshots (ignored by git); `make screenshots` copies them into docs/."""
FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]  # software WebGL works with these

try:
    import playwright.sync_api  # noqa: F401

    _missing = None if Path(CHROMIUM).exists() else f"no Chromium at {CHROMIUM} (Debian package `chromium`)"
except ImportError:
    _missing = "the playwright Python package is not installed"
pytestmark = pytest.mark.skipif(
    _missing is not None, reason=f"browser tests skipped: {_missing}; `make test` installs both"
)


@contextmanager
def serve_live(data_dir: Path, tmp: Path, task: str):
    """The app for ``task`` (its tiny pool) under a real uvicorn server in a thread: SimpleNamespace(url, app,
    client, settings)."""

    st = Settings(
        data_dir=data_dir,
        artifact_dir=tmp / "artifacts",
        database_url=f"sqlite:///{tmp / 'curripo.db'}",
        task=task,
        pool_profile="tiny",
        admin_token=ADMIN,
    )
    app = create_app(st)
    with live_server(app) as port:
        url = f"http://127.0.0.1:{port}"
        with httpx.Client(base_url=url, timeout=60) as client:
            yield SimpleNamespace(url=url, app=app, client=client, settings=st)


@pytest.fixture(scope="module")
def live(data_dir, tmp_path_factory):
    with serve_live(data_dir, tmp_path_factory.mktemp("pages"), "hc-1d") as lv:
        yield lv


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        yield b
        b.close()


def new_user(live, name: str, scripted: dict | None = None) -> tuple[int, str, str]:
    body = {"name": name} if scripted is None else {"name": name, "scripted": scripted}
    u = live.client.post("/users", json=body, headers=auth(ADMIN)).json()
    link = live.client.get(f"/users/{u['id']}/label-link", headers=auth(ADMIN))
    assert link.status_code == 200 and "#code=" in link.json()["url"], link.text
    return u["id"], u["token"], link.json()["url"]


def open_page(browser, link: str):
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    page = ctx.new_page()
    page.goto(link)
    page.wait_for_selector("body[data-query-id]", timeout=60_000)
    return ctx, page


def scene_frame(page, live):
    """The viser client's frame, once the scene holds every node the pair recording should have."""
    page.wait_for_function("() => document.getElementById('scene').src.includes('/label/viser/')")
    frame = page.frame_locator("#scene").owner.element_handle().content_frame()
    model = live.app.state.scenes.model(live.app.state.pool.get().task)
    expected = node_names(model)
    frame.wait_for_function(
        """(names) => { const t = window.__viserSceneTree; if (!t) return false;
                        const s = t.getState(); return names.every((n) => n in s); }""",
        arg=expected,
        timeout=90_000,
    )
    return frame, expected


def prefs(live, user_id: int) -> list[tuple[int, str]]:
    """What the API says this user has answered (GET /users/{id}/preferences, as the admin)."""
    r = live.client.get(f"/users/{user_id}/preferences", headers=auth(ADMIN))
    assert r.status_code == 200, r.text
    return [(p["query_id"], p["choice"]) for p in r.json()]


def dismiss_webgl_note(frame) -> None:
    """viser's client says so when WebGL runs in software (headless here: no GPU); not the page's."""
    note = frame.get_by_text("Software WebGL rendering detected")
    try:
        note.wait_for(timeout=3000)
    except Exception:  # playwright's TimeoutError: no note this time
        return
    frame.locator(".mantine-Notification-root button").first.click()
    note.wait_for(state="hidden", timeout=5000)


def lane_pixels(png: bytes) -> dict[str, tuple[float, float]]:
    """Per lane: the share of the picture's pixels drawn in that lane's colour, and where they sit
    across it (mean x, 0 = left edge, 1 = right edge). A pixel counts when its hue is within 15 degrees
    of the colour's and it is saturated: lit or in shade, but not the grey floor nor the white sky."""
    hsv = np.asarray(Image.open(io.BytesIO(png)).convert("RGB").convert("HSV"), dtype=float)
    hue, sat, val = hsv[..., 0] * 360 / 256, hsv[..., 1] / 255, hsv[..., 2] / 255
    xs = np.broadcast_to(np.linspace(0, 1, hsv.shape[1]), hue.shape)
    out = {}
    for lane, spec in LANES.items():
        h = colorsys.rgb_to_hsv(*(c / 255 for c in spec.rgb))[0] * 360
        near = (np.abs((hue - h + 180) % 360 - 180) <= 15) & (sat >= 0.45) & (val >= 0.2)
        out[lane] = (float(near.mean()), float(xs[near].mean()) if near.any() else float("nan"))
    return out


def assert_robots_in_lane_colours(page, live, legend: str = "{LANE} lane ({colour})"):
    """The page names each lane's colour (scene.LANES) and, three times a moment apart while the pair plays,
    each robot covers >= 1 % of the scene in its colour, the LEFT one on the left; the scene's canvas."""
    assert "{{" not in page.content()  # every placeholder of label.html filled in by the server
    for lane, cls in (("left", "l"), ("right", "r")):
        spec = LANES[lane]
        assert legend.format(LANE=lane.upper(), colour=spec.colour) in page.inner_text(f".legend .{cls}")
        assert page.eval_on_selector(f".legend .{cls}", "e => getComputedStyle(e).color") == spec.css
        assert page.eval_on_selector(f"#{lane}", "e => getComputedStyle(e).color") == spec.css
    frame, _ = scene_frame(page, live)
    dismiss_webgl_note(frame)
    canvas = frame.locator("canvas").first
    box = canvas.bounding_box()
    assert box is not None and box["width"] / box["height"] >= 2.0  # the width the camera is framed for
    shares = []
    for _ in range(3):  # a moment apart, while the robots run
        page.wait_for_timeout(400)
        shares.append(lane_pixels(canvas.screenshot()))
    for lane in LANES:
        low = min(s[lane][0] for s in shares)
        assert low >= 0.01, (lane, shares)
    assert all(s["left"][1] < 0.5 < s["right"][1] for s in shares), shares  # LEFT on the left
    return canvas


@pytest.mark.slow  # software WebGL for a minute (a core of Chromium); CI runs it in the slow tier
def test_each_robot_is_drawn_in_its_lane_colour(live, browser):
    """What a person sees: the page names each lane's colour (from scene.LANES), and while the pair plays
    each robot covers at least 1 % of the scene in that colour, the LEFT one on the left. The page's
    picture for docs/labelling.md is taken here, the module's first test: in this headless Chromium
    (software WebGL), viser's in-canvas text (the lanes' names, the ruler's numbers) draws in the first
    scene opened and in later pairs on the same page, but often not in scenes other tests open later."""
    _, _, link = new_user(live, "lena")
    ctx, page = open_page(browser, link)
    try:
        canvas = assert_robots_in_lane_colours(page, live)
        # the lanes' names over the robots are text drawn in the canvas once its font has loaded (slow in
        # software WebGL; nothing in the DOM to wait for): the picture for the docs waits for dark text
        # pixels up there, where nothing else is dark and grey
        for _ in range(40):
            top = np.asarray(Image.open(io.BytesIO(canvas.screenshot())).convert("HSV"), dtype=float)
            top = top[: top.shape[0] * 2 // 5]
            if ((top[..., 2] < 90) & (top[..., 1] < 60)).sum() > 40:
                break
            page.wait_for_timeout(500)
        SHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SHOTS / "label-page.png"))
    finally:
        ctx.close()


@pytest.mark.slow  # its own service, a training and a traversal, then a browser (~75 s)
def test_my_robot_view_replays_the_served_robot_beside_the_run_its_model_rates_best(data_dir, tmp_path, browser):
    """Once a person's answers trained a model and a robot is served, R (or the button) shows that robot
    (left, in the left lane's colour) beside the pool run their model rates best (right); R again goes back
    to the pair. Before that the page says there is no robot yet."""
    # its own service: the robot's traversal must not become the other tests' latest one
    with serve_live(data_dir, tmp_path, "hc-1d") as live:
        c, st, eng = live.client, live.settings, live.app.state.engine
        uid, tok, link = new_user(live, "rob")
        ctx, page = open_page(browser, link)
        try:
            page.keyboard.press("r")  # no model yet: a notice, the pair stays
            page.wait_for_function("() => document.getElementById('notice').textContent.includes('no robot')")
            assert "robot" not in (page.get_attribute("body", "class") or "")
            for i in range(8):
                q = c.get(f"/users/{uid}/queries/next", headers=auth(tok)).json()
                c.post(
                    f"/users/{uid}/preferences",
                    json={"query_id": q["query_id"], "choice": "ab"[i % 2]},
                    headers=auth(tok),
                )
            assert c.post("/reward-models/train", json={"user_ids": [uid]}, headers=auth(ADMIN)).status_code == 202
            work_loop(eng, Executors(st, eng, PoolState(st)).table(), once=True)
            params = {"stage_steps": 2048, "budget_steps": 2048, "probe_episodes": 2, "probe_steps": 100, "c_lo": 0.0}
            r = c.post("/traversals", json={"params": params, "user_ids": [uid]}, headers=auth(ADMIN))
            assert r.status_code == 202, r.text
            work_loop(eng, Executors(st, eng, PoolState(st)).table(), once=True)
            served = c.get(f"/users/{uid}/policy", headers=auth(tok)).json()["checkpoint_id"]
            page.click("#robot")
            page.wait_for_function(f"() => document.body.dataset.robot === '{served}'")
            assert_robots_in_lane_colours(page, live, legend="{LANE}: ")
            assert "your robot" in page.inner_text("#legend-l") and "favourite" in page.inner_text("#legend-r")
            assert page.inner_text("#policy").startswith("your robot: served") and page.inner_text("#notice") == ""
            assert page.inner_text("#answered") == "answered: 8"
            # 8 answers hold one or two held-out ones: too few to show an accuracy; the header says how many it needs
            n = c.get(f"/users/{uid}", headers=auth(tok)).json()["reward_model"]["heldout_pairs"]
            assert 1 <= n < 10
            assert page.inner_text("#rm") == f"reward model: v1 (held-out accuracy: {n} of 10 answers so far)"
            SHOTS.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(SHOTS / "label-page-my-robot.png"))
            qid = page.get_attribute("body", "data-query-id")
            page.click("header h1")  # the keys are the page's once it has the focus (not the scene's, as the hint says)
            page.keyboard.press("r")  # back to the pairs: the same pair as before
            page.wait_for_function("() => !document.body.classList.contains('robot')")
            page.wait_for_function(f"() => document.getElementById('scene').dataset.queryId === '{qid}'")
        finally:
            ctx.close()
        other, otok, olink = new_user(live, "ros")  # another person's robot is not theirs to see
        so = httpx.Client(base_url=live.url)
        assert so.post("/label/session", json={"code": olink.split("#code=")[1]}).status_code == 200
        assert so.get("/label/api/robot").status_code == 404
        assert so.get(f"/label/robots/{served}.viser").status_code == 404
        assert httpx.get(live.url + f"/label/robots/{served}.viser").status_code == 401
        so.close()


@pytest.mark.slow  # the lane test's second task (~60 s of software WebGL)
def test_each_hopper_is_drawn_in_its_lane_colour_too(data_dir, tmp_path, browser):
    """The same for Hopper, whose robot is thinner than HalfCheetah's: each still covers >= 1 % of the scene."""
    build_pool("h-1d", "tiny", data_dir)
    with serve_live(data_dir, tmp_path, "h-1d") as hop:
        _, _, link = new_user(hop, "hanna")
        ctx, page = open_page(browser, link)
        try:
            assert_robots_in_lane_colours(page, hop)
            SHOTS.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(SHOTS / "label-page-hopper.png"))
        finally:
            ctx.close()


@pytest.mark.slow  # software WebGL for a minute (a core of Chromium)
def test_label_page_renders_the_robot_and_stores_left_better(live, browser):
    uid, _, link = new_user(live, "ann")
    ctx, page = open_page(browser, link)
    try:
        assert "code=" not in page.url  # the link's code left the address bar before anything showed
        cookie = next(c for c in ctx.cookies() if c["name"] == "curripo_label")
        assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
        assert "curripo_label" not in page.evaluate("document.cookie")
        qid = int(page.get_attribute("body", "data-query-id"))
        frame, expected = scene_frame(page, live)
        # the robot: every geom of the MuJoCo model in both lanes (7 capsules + the floor for HalfCheetah)
        assert {"/left/torso/torso", "/right/torso/torso", "/right/ffoot/ffoot", "/left/floor/floor"} <= set(expected)
        state = frame.evaluate("() => Object.keys(window.__viserSceneTree.getState())")
        assert set(expected) <= set(state)
        assert page.inner_text("#answered") == "answered: 0"

        page.click("#left")
        page.wait_for_function(f"() => document.body.dataset.queryId && document.body.dataset.queryId !== '{qid}'")
        assert prefs(live, uid) == [(qid, "a")]  # exactly that preference, for that user
        # the counter is its own DOM update, after the next pair's id: waited for, not raced (a loaded machine)
        page.wait_for_function("() => document.getElementById('answered').textContent === 'answered: 1'")
        nxt = int(page.get_attribute("body", "data-query-id"))
        with Session(live.app.state.engine) as s:
            q = s.get(PairQuery, nxt)
            assert q.user_id == uid and q.id != qid
        scene_frame(page, live)  # the next pair's scene loads by itself
        page.keyboard.press("ArrowRight")  # the keyboard works as the buttons do
        page.wait_for_function(f"() => document.body.dataset.queryId !== '{nxt}'")
        assert prefs(live, uid) == [(qid, "a"), (nxt, "b")]
        page.keyboard.press("u")  # undo: the last answer is gone and its pair is shown again
        page.wait_for_function(f"() => document.body.dataset.undone === '{nxt}'")
        page.wait_for_function(f"() => document.body.dataset.queryId === '{nxt}'")
        assert prefs(live, uid) == [(qid, "a")] and "shown again" in page.inner_text("#notice")
        page.wait_for_function("() => document.getElementById('answered').textContent === 'answered: 1'")
    finally:
        ctx.close()


@pytest.mark.slow  # two browsers labelling at once (~75 s)
def test_two_people_label_at_once_under_their_own_users(live, browser):
    (ua, _, la), (ub, _, lb) = new_user(live, "carla"), new_user(live, "dev")
    (ca, pa), (cb, pb) = open_page(browser, la), open_page(browser, lb)
    try:
        qa, qb = int(pa.get_attribute("body", "data-query-id")), int(pb.get_attribute("body", "data-query-id"))
        scene_frame(pa, live), scene_frame(pb, live)
        pa.click("#left")
        pb.click("#right")
        pa.wait_for_function(f"() => document.body.dataset.queryId !== '{qa}'")
        pb.wait_for_function(f"() => document.body.dataset.queryId !== '{qb}'")
        assert prefs(live, ua) == [(qa, "a")] and prefs(live, ub) == [(qb, "b")]
    finally:
        ca.close()
        cb.close()


def test_without_a_valid_session_the_page_shows_an_error_not_a_pair(live, browser):
    uid, _, link = new_user(live, "eve")
    with Session(live.app.state.engine) as s:
        n_sessions = len(s.exec(select(LabelSession)).all())
    for url in (live.url + "/label", live.url + "/label#code=not-a-real-code-at-all"):
        ctx = browser.new_context()
        page = ctx.new_page()
        page.goto(url)
        page.wait_for_selector("#error", state="visible", timeout=30_000)
        text = page.inner_text("#error")
        assert "labelling session" in text or "unknown or has expired" in text, text
        assert page.get_attribute("body", "data-query-id") is None
        assert page.get_attribute("#scene", "src") == "about:blank"
        ctx.close()
    with Session(live.app.state.engine) as s:
        assert len(s.exec(select(LabelSession)).all()) == n_sessions  # a bad code opened nothing


def test_pages_only_talk_to_their_own_origin(live, browser):
    """viser's client fetches whatever ?playbackPath= names: the CSP keeps a crafted link from playing
    a foreign recording (with its HTML) on this origin."""
    for path in ("/label", "/label/viser/", "/dashboard"):
        csp = live.client.get(path).headers["content-security-policy"]
        assert "connect-src 'self'" in csp and "frame-ancestors 'self'" in csp
    ctx = browser.new_context()
    page = ctx.new_page()
    blocked = []
    page.on("console", lambda m: blocked.append(m.text) if "Content Security Policy" in m.text else None)
    page.goto(live.url + "/label/viser/?playbackPath=" + "http://localhost:9/evil.viser")

    def refused() -> bool:
        return any("connect-src" in t and "localhost:9" in t for t in blocked)

    for _ in range(300):  # until the client has tried (3 s used to be enough, but not on a loaded machine)
        if refused():
            break
        page.wait_for_timeout(100)
    ctx.close()
    assert refused(), blocked


def test_the_playback_speed_a_person_picks_stays_set_for_the_next_pairs_and_after_a_reload(live, browser):
    """Issue 19 part 4: the speed menu above the scene starts at the task's own speed, and what the person picks
    plays this pair again at once, the pair after it (loading behind) and every later pair, after a reload too
    (kept on the browser); the legend says what it means against real time (HalfCheetah: 2x real time)."""
    uid, _, link = new_user(live, "ida")
    ctx, page = open_page(browser, link)
    assert page.input_value("#speed-choice") == "1" and "speed%3D1" in page.get_attribute("#scene", "src")
    assert page.inner_text("#speed") == "shown at real time"
    page.select_option("#speed-choice", "2")
    page.wait_for_function("() => document.getElementById('scene').src.includes('speed%3D2')")
    assert "2.00x real time" in page.inner_text("#speed")
    first = page.get_attribute("body", "data-query-id")
    page.click("#left")
    page.wait_for_function(
        f"() => document.body.dataset.queryId !== '{first}' && !document.getElementById('left').disabled"
    )
    for frame in ("#scene", "#scene-next"):
        assert "speed%3D2" in page.get_attribute(frame, "src"), frame
    page.reload()
    page.wait_for_selector("body[data-query-id]", timeout=60_000)
    assert page.input_value("#speed-choice") == "2" and "speed%3D2" in page.get_attribute("#scene", "src")
    page.focus("#speed-choice")
    page.keyboard.press("ArrowDown")  # the menu's own keys pick a speed and answer nothing
    page.wait_for_function("() => document.getElementById('scene').src.includes('speed%3D4')")
    page.focus("#speed-choice")
    page.keyboard.press("ArrowRight")  # elsewhere on the page: "right better"
    page.wait_for_timeout(500)  # an answer the key might have sent would be stored by now
    assert len(prefs(live, uid)) == 1
    ctx.close()


def test_a_pairs_scene_plays_at_the_speed_asked_and_a_speed_not_offered_is_refused(live):
    """The recording at speed 2 lasts half as long as at 1 (the last pose's hold apart), each cached once, and a
    speed the page does not offer is a 422 that records nothing."""
    from app.ui.scene import HOLD_S, decode

    _, _, link = new_user(live, "jo")
    c = httpx.Client(base_url=live.url, timeout=60)
    assert c.post("/label/session", json={"code": link.split("#code=")[1]}).status_code == 200
    qid = c.get("/label/api/next").json()["query_id"]
    dur = {}
    for sp in ("1", "2"):
        r = c.get(f"/label/scenes/{qid}.viser", params={"speed": sp})
        assert r.status_code == 200, r.text
        dur[sp] = decode(r.content)["durationSeconds"] - HOLD_S
    assert dur["1"] == pytest.approx(2 * dur["2"])
    cache = live.app.state.scenes.cache_dir
    before = sorted(cache.rglob("*.viser"))
    for bad in ("3", "0", "-1", "1x", "nan", ""):
        r = c.get(f"/label/scenes/{qid}.viser", params={"speed": bad})
        assert r.status_code == 422, (bad, r.text)
    assert sorted(cache.rglob("*.viser")) == before
    c.close()


def test_label_api_unhappy_paths(live):
    """Over plain HTTP: each refusal is a 4xx with a reason, and writes nothing."""
    c = live.client
    ua, ta, la = new_user(live, "fay")
    ub, tb, lb = new_user(live, "gus")
    assert c.get(f"/users/{ua}/label-link", headers=auth(ta)).status_code == 403  # admin only
    assert c.get("/users/99999/label-link", headers=auth(ADMIN)).status_code == 404
    for body in ({"code": "x" * 20}, {"code": 5}, {}, {"code": la.split("#code=")[1], "extra": 1}):
        r = c.post("/label/session", json=body)
        assert r.status_code in (401, 422) and "detail" in r.json(), (body, r.text)
    sa, sb = httpx.Client(base_url=live.url), httpx.Client(base_url=live.url)
    for s, link in ((sa, la), (sb, lb)):
        r = s.post("/label/session", json={"code": link.split("#code=")[1]})
        assert r.status_code == 200 and "curripo_label" in s.cookies
    assert httpx.get(live.url + "/label/api/next").status_code == 401  # no cookie
    qa = sa.get("/label/api/next").json()["query_id"]
    assert sb.get(f"/label/scenes/{qa}.viser").status_code == 404  # another user's pair: not found
    scene = sa.get(f"/label/scenes/{qa}.viser")
    assert scene.status_code == 200 and len(scene.content) > 1000
    before = prefs(live, ub)
    for body, code in (
        ({"query_id": qa, "choice": "a"}, 404),
        ({"query_id": qa, "choice": "left"}, 422),
        ({"query_id": "1", "choice": "a"}, 422),
    ):
        r = sb.post("/label/api/answer", json=body)
        assert r.status_code == code and "detail" in r.json(), r.text
    assert (
        sa.post(
            "/label/api/answer", content=b'{"query_id": %d, "choice": "a"}' % qa, headers={"Content-Type": "text/plain"}
        ).status_code
        == 422
    )  # a form post's type: refused
    assert prefs(live, ub) == before and prefs(live, ua) == []
    assert sa.post("/label/api/answer", json={"query_id": qa, "choice": "equal"}).status_code == 201
    assert sa.post("/label/api/answer", json={"query_id": qa, "choice": "a"}).status_code == 409
    assert prefs(live, ua) == [(qa, "equal")]
    # undo: only one's own latest answer; nothing to undo is a 409; the undone pair is the next one shown
    assert httpx.post(live.url + "/label/api/undo").status_code == 401
    r = sb.post("/label/api/undo")
    assert r.status_code == 409 and "no answer to undo" in r.json()["detail"]
    r = sa.post("/label/api/undo")
    assert r.status_code == 200 and r.json()["undone"]["query_id"] == qa and r.json()["answered"] == 0, r.text
    assert prefs(live, ua) == [] and sa.get("/label/api/next").json()["query_id"] == qa
    sa.close()
    sb.close()


def cell_numbers(text: str) -> dict[str, float]:
    """'C 0.93 / G 0.56' -> {'C': 0.93, 'G': 0.56}; 'ρ 0.50' -> {'ρ': 0.5}."""
    return {k: float(v) for k, v in re.findall(r"(C|G|ρ) (-?\d+\.\d+)", text)}


def test_dashboard_shows_users_jobs_the_wake_tree_and_g_beside_c_for_scripted_users(live, browser):
    c = live.client
    users = []
    for name, target, scripted in (("hana", 0.0, True), ("ivo", 1.0, False)):  # a scripted user and a person
        uid, tok, _ = new_user(live, name, {"target": [target], "eta": [0.5], "bandwidth": 1.0} if scripted else None)
        for _ in range(8):
            q = c.get(f"/users/{uid}/queries/next", headers=auth(tok)).json()
            v = [
                np.mean([f[0] for f in c.get(f"/segments/{s}", headers=auth(tok)).json()["features"]])
                for s in q["segments"]
            ]
            choice = "a" if abs(v[0] - target) < abs(v[1] - target) else "b"
            c.post(f"/users/{uid}/preferences", json={"query_id": q["query_id"], "choice": choice}, headers=auth(tok))
        users.append(uid)
    c.post("/reward-models/train", json={"user_ids": users}, headers=auth(ADMIN))
    st, eng = live.settings, live.app.state.engine
    work_loop(eng, Executors(st, eng, PoolState(st)).table(), once=True)
    # c_stop 1: only the budget ends it (two stages), however well pi_0 or stage 1 already rates
    tiny = {
        "stage_steps": 2048,
        "budget_steps": 4096,
        "probe_episodes": 2,
        "probe_steps": 100,
        "c_lo": 0.0,
        "c_stop": 1.0,
    }
    tid = c.post("/traversals", json={"params": tiny}, headers=auth(ADMIN)).json()["traversal_id"]
    work_loop(eng, Executors(st, eng, PoolState(st)).table(), once=True)
    trav = c.get(f"/traversals/{tid}", headers=auth(ADMIN)).json()
    assert trav["status"] == "succeeded" and len(trav["wake"]) == 3

    ctx = browser.new_context(viewport={"width": 1280, "height": 1000})
    page = ctx.new_page()
    try:
        page.goto(live.url + "/dashboard")
        page.fill("#token", "wrong-token")
        page.click("#login button")
        page.wait_for_function("() => document.getElementById('err').textContent.includes('refused')")
        page.fill("#token", ADMIN)
        page.click("#login button")
        page.wait_for_selector("#tree g[data-node]", timeout=30_000)
        assert page.locator("#tree g[data-node]").count() == len(trav["wake"])
        for u in users:
            assert page.locator("#users td", has_text=str(u)).count() >= 1
        assert page.locator("#jobs tr").count() >= 3  # header + the bank fit + the traversal
        # the served path of a chosen user: from its assigned checkpoint up to pi_0
        served = c.get(f"/users/{users[1]}/policy", headers=auth(ADMIN)).json()["checkpoint_id"]
        byid = {n["checkpoint_id"]: n for n in trav["wake"]}
        path, node = set(), served
        while node is not None:
            path.add(node)
            node = byid[node]["parent_id"]
        page.select_option("#pick", str(users[1]))
        page.wait_for_selector("#tree g.on-path")
        on = {int(x) for x in page.eval_on_selector_all("#tree g.on-path", "els => els.map(e => e.dataset.node)")}
        assert on == path
        assert page.locator("#comp td.served").count() == len(users)  # each user's served cell
        # the scripted user: C and G in every cell, its agreement rho; the person: C only, no ground truth
        hana, ivo = users
        ag = trav["agreement"]
        assert ag["user_ids"] == [hana]
        for uid in users:
            cells = page.locator(f'#comp tr[data-user="{uid}"] td.num').all_inner_texts()[: len(trav["wake"])]
            for ck, text in zip(trav["wake"], cells):
                want = trav["competence"][str(ck["checkpoint_id"])][str(uid)]
                got = cell_numbers(text)
                assert got["C"] == pytest.approx(want["c"], abs=0.006), text
                if uid == hana:
                    assert want["g"] is not None and got["G"] == pytest.approx(want["g"], abs=0.006), text
                else:
                    assert want["g"] is None and "G" not in got, text
        rho = page.inner_text(f'#comp tr[data-user="{hana}"] td.agree')
        if ag["per_user"][str(hana)] is None:
            assert "undefined" in rho
        else:
            assert cell_numbers(rho)["ρ"] == pytest.approx(ag["per_user"][str(hana)], abs=0.006), rho
        assert page.inner_text(f'#comp tr[data-user="{ivo}"] td.agree') == "no ground truth (person)"
        summary = page.inner_text("#comp #agreement")
        assert "1 scripted user(s)" in summary and f"{len(trav['wake'])} checkpoint(s) with G" in summary, summary
        if ag["mean"] is None:
            assert "mean ρ undefined" in summary, summary
        else:
            mean, worst = (float(re.search(rf"{k} ρ (-?\d+\.\d+)", summary).group(1)) for k in ("mean", "worst"))
            assert (mean, worst) == (pytest.approx(ag["mean"], abs=0.006), pytest.approx(ag["worst"], abs=0.006))
            assert f"(user {hana} hana)" in summary, summary
        kind = {u: page.inner_text(f'#users tr[data-user="{u}"] td.kind') for u in users}
        assert kind == {hana: "scripted, target 0.00", ivo: "person"}
        page.wait_for_timeout(300)
        SHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SHOTS / "dashboard.png"), full_page=True)
    finally:
        ctx.close()


@pytest.mark.slow  # a browser over a training and two traversals, ~30-50 s (the dashboard test beside it stays fast)
def test_dashboard_trains_starts_and_cancels_from_its_buttons_lists_earlier_traversals_and_fits_1280_px(live, browser):
    """The operator's buttons do what the API does (train the ticked users, start a traversal of them,
    cancel a queued job), the traversals list shows the earlier ones and shows the one clicked, and at
    1280 x 800 no table runs past its panel."""
    c, st, eng = live.client, live.settings, live.app.state.engine
    uid, tok, _ = new_user(live, "omar")
    for i in range(6):
        q = c.get(f"/users/{uid}/queries/next", headers=auth(tok)).json()
        c.post(f"/users/{uid}/preferences", json={"query_id": q["query_id"], "choice": "ab"[i % 2]}, headers=auth(tok))

    def run_jobs() -> None:
        work_loop(eng, Executors(st, eng, PoolState(st)).table(), once=True)

    def last_job() -> dict:
        return c.get("/jobs?limit=1", headers=auth(ADMIN)).json()[0]

    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    page = ctx.new_page()
    try:
        page.goto(live.url + "/")  # the service's address sends people to the dashboard
        assert page.url.endswith("/dashboard")
        page.fill("#token", ADMIN)
        page.click("#login button")
        page.wait_for_selector(f'#users input[data-pick="{uid}"]')
        assert page.input_value("#stage_steps") == str(TraversalConfig.stage_steps)  # the schema's defaults
        page.check(f'#users input[data-pick="{uid}"]')
        assert page.inner_text("#who") == f"of users {uid}"
        page.click("#train")
        page.wait_for_function("() => document.getElementById('notice').textContent.includes('queued')")
        job = last_job()
        assert job["kind"] == "train_reward_models" and job["status"] == "queued"
        assert f"job {job['id']} queued for users {uid}" in page.inner_text("#notice")
        run_jobs()
        assert c.get(f"/users/{uid}", headers=auth(ADMIN)).json()["reward_model"] is not None
        # a traversal of the ticked user, then cancelled from its job's row while it waits
        page.fill("#stage_steps", "2048")
        page.fill("#budget_steps", "2048")
        page.click("#traverse")
        page.wait_for_function("() => document.getElementById('notice').textContent.includes('covering users')")
        first = last_job()
        assert first["kind"] == "traversal" and first["status"] == "queued"
        page.click(f'#jobs button[data-cancel="{first["id"]}"]')
        page.wait_for_function("() => document.getElementById('notice').textContent.includes('cancelled')")
        assert c.get(f"/jobs/{first['id']}", headers=auth(ADMIN)).json()["status"] == "cancelled"
        # a second one runs; the list holds both, the newest shown, the earlier one shown once clicked
        page.click("#traverse")
        page.wait_for_function(
            "(n) => document.getElementById('notice').textContent.includes('job ' + n)", arg=first["id"] + 1
        )
        run_jobs()
        travs = c.get("/traversals?limit=2", headers=auth(ADMIN)).json()
        new, old = travs[0]["id"], travs[1]["id"]
        assert travs[0]["status"] == "succeeded" and travs[1]["status"] == "cancelled" and travs[0]["user_ids"] == [uid]
        page.wait_for_selector(f'#travs tr.shown[data-trav="{new}"]', timeout=15_000)
        page.wait_for_selector("#tree g[data-node]")
        page.click(f'#travs tr[data-trav="{old}"]')
        page.wait_for_selector(f'#travs tr.shown[data-trav="{old}"]')
        assert page.locator("#tree g[data-node]").count() == 0  # cancelled before its first stage: no wake
        assert "cancelled" in page.inner_text("#trav")
        page.click(f'#travs tr[data-trav="{new}"]')
        page.wait_for_selector("#tree g[data-node]")
        page.wait_for_timeout(300)
        over = page.evaluate(
            """() => [...document.querySelectorAll('section')].filter((s) => s.scrollWidth > s.clientWidth + 1)
                       .map((s) => s.querySelector('h2').textContent.trim().slice(0, 40))"""
        )
        assert over == [] and page.evaluate("() => document.documentElement.scrollWidth") <= 1280, over
        SHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SHOTS / "dashboard-1280x800.png"))
        # a newcomer trains; Grow continues the finished wake for everyone (no user ticked): the kept checkpoints
        # are drawn faded, the grown stages in bold, and the traversal's row says where it grew from
        pia, pia_tok, _ = new_user(live, "pia")
        for _ in range(6):
            q = c.get(f"/users/{pia}/queries/next", headers=auth(pia_tok)).json()
            c.post(f"/users/{pia}/preferences", json={"query_id": q["query_id"], "choice": "a"}, headers=auth(pia_tok))
        c.post("/reward-models/train", json={"user_ids": [pia]}, headers=auth(ADMIN))
        run_jobs()
        page.uncheck(f'#users input[data-pick="{uid}"]')
        page.click(f'#travs button[data-grow="{new}"]')
        page.wait_for_function("() => document.getElementById('notice').textContent.includes('grows traversal')")
        run_jobs()
        grown = c.get("/traversals?limit=1", headers=auth(ADMIN)).json()[0]
        assert grown["continued_from"] == new and grown["status"] == "succeeded"
        assert {uid, pia} <= set(grown["user_ids"])  # every trained user (this module's other tests' too)
        assert f"covering users {', '.join(map(str, grown['user_ids']))}" in page.inner_text("#notice")
        page.wait_for_selector(f'#travs tr.shown[data-trav="{grown["id"]}"]', timeout=15_000)
        page.wait_for_selector("#tree g.inherited")
        detail_ = c.get(f"/traversals/{grown['id']}", headers=auth(ADMIN)).json()
        assert (
            page.locator("#tree g.inherited").count()
            == grown["inherited"]
            == len(detail_["wake"]) - grown["stage_count"]
        )
        assert page.locator("#tree g.grown").count() == grown["stage_count"]
        assert f"traversal {new} ({grown['inherited']} checkpoints kept)" in page.inner_text(
            f'#travs tr[data-trav="{grown["id"]}"]'
        )
        assert f"Grown from traversal {new}" in page.inner_text("#grownnote")
        page.wait_for_timeout(300)
        page.screenshot(path=str(SHOTS / "dashboard-grown.png"))
    finally:
        ctx.close()


@pytest.mark.slow  # a timed walk through several pairs (~85 s)
def test_the_next_pairs_scene_loads_before_the_answer_and_an_answer_shows_it_at_once(live, browser):
    """While the person watches a pair, the page loads the next pair's scene behind it (its recording is
    fetched before the answer is sent); the answer brings it to the front, drawn. The time from the key
    press to the drawn pair is measured here for docs/labelling.md (never asserted)."""
    import time

    uid, _, link = new_user(live, "pia")
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    page = ctx.new_page()
    seen: list[str] = []
    page.on("request", lambda r: seen.append(r.method + " " + r.url))
    timings = []
    try:
        page.goto(link)
        page.wait_for_selector("body[data-upcoming]", timeout=60_000)
        assert page.inner_text("#instruction") == "Which robot runs the way you want?"  # hc-1d's own words
        for _ in range(3):
            qid, nxt = (
                int(page.get_attribute("body", "data-query-id")),
                int(page.get_attribute("body", "data-upcoming")),
            )
            scene_frame(page, live)
            behind = page.frame_locator("#scene-next").owner.element_handle().content_frame()
            model = live.app.state.scenes.model(live.app.state.pool.get().task)
            behind.wait_for_function(
                """(names) => { const t = window.__viserSceneTree; if (!t) return false;
                                const s = t.getState(); return names.every((n) => n in s); }""",
                arg=node_names(model),
                timeout=90_000,
            )
            # (the page asks for its playback speed: /label/scenes/<id>.viser?speed=<s>)
            fetched = [i for i, r in enumerate(seen) if r.split("?")[0].endswith(f"/label/scenes/{nxt}.viser")]
            assert fetched and not any("/label/api/answer" in r for r in seen[fetched[0] :]), seen[-6:]
            t0 = time.perf_counter()
            page.keyboard.press("ArrowLeft")
            page.wait_for_function(
                "(n) => document.getElementById('scene').dataset.queryId === String(n) && document.body.dataset.swapMs",
                arg=nxt,
            )
            timings.append((time.perf_counter() - t0, float(page.get_attribute("body", "data-swap-ms"))))
            # the pair in front is the one asked next, drawn already: the scene tree holds the robots
            front = page.frame_locator("#scene").owner.element_handle().content_frame()
            assert front.evaluate("() => Object.keys(window.__viserSceneTree.getState()).length") >= len(
                node_names(model)
            )
            page.wait_for_function(
                f"() => document.body.dataset.queryId === '{nxt}' && document.body.dataset.upcoming !== '{nxt}'"
            )
            assert prefs(live, uid)[-1] == (qid, "a")
        OUT = SHOTS.parent
        OUT.mkdir(parents=True, exist_ok=True)
        (OUT / "label-timing.txt").write_text(
            "key press -> next pair drawn (s, measured by the test; page's own ms from the key event):\n"
            + "\n".join(f"{a:.3f} s  (page {b:.0f} ms)" for a, b in timings)
            + "\n"
        )
    finally:
        ctx.close()


@pytest.mark.slow  # its own service, 20 answers in a browser and a training between (~60 s)
def test_a_new_person_answers_20_pairs_and_undoes_one_and_is_shown_exactly_the_prepared_pairs(
    data_dir, tmp_path, browser
):
    """The label page shows a new person the pool's first set with every fifth pair from their own held-out set,
    and once their K models have trained, the pairs those disagree on most: every pair shown is recomputed
    here outside the service (queries.py, from the stored bank, the same seed and what was asked). An undo
    shows its pair again and the list goes on where it was."""
    from app.models import RewardModel
    from curripo_core.queries import (
        FIRST_SET,
        HELDOUT_EVERY,
        HELDOUT_SIZE,
        PLAN_CANDIDATES,
        PLAN_SIZE,
        first_set,
        held_out_pairs,
        most_disagreed,
        plan_seed,
    )
    from curripo_core.reward_bank import assemble_bank

    with serve_live(data_dir, tmp_path, "hc-1d") as live:
        c, st, eng = live.client, live.settings, live.app.state.engine
        uid, tok, link = new_user(live, "noor")
        ctx, page = open_page(browser, link)
        shown: list[int] = []

        def answer(key: str) -> None:
            page.wait_for_function("() => !document.getElementById('left').disabled", timeout=60_000)  # not busy
            qid = page.get_attribute("body", "data-query-id")
            shown.append(int(qid))
            page.keyboard.press(key)
            page.wait_for_function(f"() => document.body.dataset.queryId !== '{qid}'", timeout=60_000)

        try:
            page.click("header h1")  # the page's keys, not the scene's
            for i in range(10):
                answer("ArrowLeft" if i % 3 else "ArrowRight")
            with Session(eng) as s:
                drawn_before = max(q.id for q in s.exec(select(PairQuery).where(PairQuery.user_id == uid)).all())
            assert c.post("/reward-models/train", json={"user_ids": [uid]}, headers=auth(ADMIN)).status_code == 202
            work_loop(eng, Executors(st, eng, PoolState(st)).table(), once=True)
            for i in range(10):
                answer("ArrowLeft" if i % 2 else "ArrowRight")
                if i == 2:  # undo the 13th answer: its pair comes back, and is answered again
                    page.wait_for_function("() => !document.getElementById('left').disabled", timeout=60_000)
                    page.keyboard.press("u")
                    page.wait_for_function(f"() => document.body.dataset.undone === '{shown[-1]}'")
                    page.wait_for_function(f"() => document.body.dataset.queryId === '{shown[-1]}'")
                    answer("ArrowLeft")
            assert len(prefs(live, uid)) == 20
        finally:
            ctx.close()
        with Session(eng) as s:
            asked = s.exec(select(PairQuery).where(PairQuery.user_id == uid).order_by(PairQuery.id)).all()
            rm = s.exec(select(RewardModel).where(RewardModel.user_id == uid)).one()
            ids = live.app.state.pool.segment_ids(s)
        # shown in the order drawn, the undone pair twice in a row, nothing skipped
        order = [q.id for q in asked]
        assert shown[:13] == order[:13] and shown[13] == shown[12] and shown[14:] == order[13:20]
        pool = live.app.state.pool.get()
        index = {sid: i for i, sid in enumerate(ids)}
        first = [(ids[a], ids[b]) for a, b in first_set(pool.segments.features, FIRST_SET)]
        held = [(ids[a], ids[b]) for a, b in held_out_pairs(len(ids), HELDOUT_SIZE, uid)]
        K = rm.members
        bank, _ = assemble_bank(
            [(local(live.app.state.settings, rm.bank_path), rm.bank_index * K + k) for k in range(K)]
        )
        before = {(index[q.seg_a], index[q.seg_b]) for q in asked if q.id <= drawn_before}
        plan = most_disagreed(
            bank, K, pool.segments.obs, pool.segments.act, 0, PLAN_SIZE, plan_seed(uid, 1), PLAN_CANDIDATES, before
        )
        assert rm.query_plan == [[ids[a], ids[b]] for a, b in plan]
        f = h = p = 0
        for j, q in enumerate(asked[:20], start=1):
            if j % HELDOUT_EVERY == 0:
                want, purpose, h = held[h], "heldout", h + 1
            elif q.id <= drawn_before:  # drawn before the model existed: the first set, then at random
                if f < len(first):
                    want, purpose, f = first[f], "first", f + 1
                else:
                    want, purpose = None, "uniform"
            else:
                want, purpose, p = tuple(rm.query_plan[p]), "active", p + 1
            assert q.purpose == purpose, (j, q.purpose, purpose)
            assert want is None or (q.seg_a, q.seg_b) == want, j
        # of the second ten: two were drawn before the training (the page keeps the pair shown and the next one
        # waiting), two are held-out pairs, and the other six came from the prepared list, in its order
        assert p == 6


def test_the_dashboard_says_how_many_users_it_does_not_list(data_dir, tmp_path, browser):
    """GET /users answers a page of at most 1,000; with 1,003 users the dashboard lists the first 1,000 and says
    that there are 1,003 (it used to show the page as if it were everyone); with 3 it says nothing."""
    from app.models import User

    with serve_live(data_dir, tmp_path, "hc-1d") as lv:
        page = browser.new_context(viewport={"width": 1280, "height": 900}).new_page()

        def listed() -> tuple[int, str]:
            page.wait_for_function("() => document.body.dataset.loaded === '1'")
            return page.locator("#users tr[data-user]").count(), page.locator("#usersnote").inner_text()

        for i in range(3):
            new_user(lv, f"p{i}")
        page.goto(lv.url + "/dashboard")
        page.fill("#token", ADMIN)
        page.click("#login button")
        assert listed() == (3, "")
        with Session(lv.app.state.engine) as s:  # the rest straight into the table: 1,000 POSTs cost minutes
            s.add_all([User(name=f"bulk{i}", token_hash=f"{i:064x}") for i in range(1000)])
            s.commit()
        page.reload()  # (the token stays in the tab's session storage)
        n, note = listed()
        assert n == 1000 and "first 1,000 of 1,003 users" in note, note
        SHOTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(SHOTS / "dashboard-many-users.png"), full_page=False)
