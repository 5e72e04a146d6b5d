"""The web annotation form in a real headless Chromium (Debian's /usr/bin/chromium, driven by Playwright), against
a real scene_server. Expected values come from direct op calls (raycast, render, seed) on the same server and from
keyloc's keypoint-file loader, never from the page's own code."""

from __future__ import annotations

import base64
import http.client
import json
import math
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from clients.annotate.server import make_server, serve_in_thread
from clients.annotate.session import Session
from clients.annotate.view import rot_x, rot_y
from keyloc.keypoints import load_keypoints
from keyloc.mesh import load_mesh
from protocol.client import Client, ServiceTimeout
from tests.conftest import REPO

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
FUZE = REPO.parent / "shared" / "data" / "pyrender_models" / "fuze.obj"
MARKER_RGB = (0x39, 0xFF, 0x14)  # .marker circle fill in style.css
VIEWPORT = {"width": 1400, "height": 900}

sync_api = pytest.importorskip("playwright.sync_api")
if not Path(CHROMIUM).exists():
    pytest.skip(f"{CHROMIUM} is not installed (apt install chromium)", allow_module_level=True)


def _mesh_file(folder: Path) -> Path:
    """fuze.obj (textured OBJ) when shared data is present, else a procedural textured box as .glb."""
    if FUZE.exists():
        for name in ("fuze.obj", "fuze.obj.mtl", "fuze_uv.jpg"):
            shutil.copy(FUZE.parent / name, folder / name)
        return folder / "fuze.obj"
    from tests.generate_fixtures import textured_box

    path = folder / "box.glb"
    textured_box().export(path)
    return path


class App:
    """The form's HTTP server in this process, on a free port, over a Session with the scene service."""

    def __init__(self, scene: str, mesh: Path, root: Path, **kw) -> None:
        self.root = root
        self.out = root / "kp.json"
        self.session = Session(scene, str(mesh), self.out, "kp.json", root, seed_views=8, **kw)
        self.session.start()
        self.server = make_server(self.session, "127.0.0.1", 0)
        serve_in_thread(self.server)
        self.url = self.server.url
        self.port = self.server.server_address[1]

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self.session.close()

    def post(self, action: str, body, ctype: str = "application/json", raw: bytes | None = None):
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        data = raw if raw is not None else json.dumps(body).encode()
        conn.request("POST", f"/api/{action}", body=data, headers={"Content-Type": ctype})
        r = conn.getresponse()
        out = r.status, json.loads(r.read() or b"{}")
        conn.close()
        return out


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("annotate")


@pytest.fixture(scope="module")
def mesh_path(workdir) -> Path:
    return _mesh_file(workdir)


@pytest.fixture(scope="module")
def app(scene_service, mesh_path, workdir):
    a = App(scene_service, mesh_path, workdir)
    assert a.session.mesh is not None, a.session.mesh_error
    yield a
    a.close()


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def page(browser, app):
    pg = browser.new_page(viewport=VIEWPORT)
    pg.set_default_timeout(15000)
    pg.goto(app.url)
    pg.wait_for_function("() => document.getElementById('view').naturalWidth > 0")
    yield pg
    pg.close()


@pytest.fixture(scope="module")
def scene(scene_service):
    with Client(scene_service) as c:
        yield c


def _view(app: App) -> dict:
    return app.session.state()["view"]


def _pose_args(app: App) -> dict:
    v = _view(app)
    return {"mesh_id": app.session.mesh["mesh_id"], "K": v["K"], "R": v["R"], "t": v["t"]}


def _mask(app: App, scene: Client) -> np.ndarray:
    """The object's mask in the page's current view, from a direct render op call."""
    v = _view(app)
    _, bufs = scene.call("render", {**_pose_args(app), "width": v["width"], "height": v["height"]})
    return bufs["mask"].astype(bool)


def _inner_pixels(mask: np.ndarray, n: int, margin: int = 6, seed: int = 0) -> list[tuple[int, int]]:
    """n (u, v) pixel centres at least `margin` px inside the mask, spread by farthest-point sampling."""
    inner = cv2.erode(mask.astype(np.uint8), np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)) > 0
    vs, us = np.nonzero(inner)
    pts = np.column_stack([us, vs]).astype(np.float64)
    assert len(pts) >= n, "the object is too small in the initial view"
    chosen = [int(np.random.default_rng(seed).integers(len(pts)))]
    d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    while len(chosen) < n:
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(pts - pts[chosen[-1]], axis=1))
    return [(int(pts[i, 0]), int(pts[i, 1])) for i in chosen]


def _img_rect(page) -> dict:
    return page.eval_on_selector(
        "#view",
        "e => { const r = e.getBoundingClientRect(); return {x: r.left, y: r.top, w: r.width, h: r.height}; }",
    )


def _css_of_pixel(page, app: App, u: float, v: float) -> tuple[float, float]:
    """Viewport CSS coordinates of image pixel centre (u, v) (the inverse of app.js's mapping)."""
    r = _img_rect(page)
    vw = _view(app)
    return r["x"] + (u + 0.5) * r["w"] / vw["width"], r["y"] + (v + 0.5) * r["h"] / vw["height"]


def _entries(page) -> list[dict]:
    return page.eval_on_selector_all("#kp-list li.kp", "els => els.map(e => ({...e.dataset}))")


def _wait_count(page, n: int) -> None:
    page.wait_for_function(f"() => document.querySelectorAll('#kp-list li.kp').length === {n}")


def _reset(app: App, page) -> None:
    """A fresh list and the initial view, through the page's own controls."""
    page.click("#clear")
    _wait_count(page, 0)
    rev = page.eval_on_selector("#view", "e => e.dataset.rev")
    page.click("#reset-view")
    page.wait_for_function(f"() => document.getElementById('view').dataset.rev !== '{rev}'")


def _click_pixel(page, app: App, u: int, v: int, expect_count: int) -> dict:
    x, y = _css_of_pixel(page, app, u, v)
    page.mouse.click(x, y)
    _wait_count(page, expect_count)
    return _entries(page)[-1]


# ---------------------------------------------------------------------------------------------------- tests


def test_page_loads_and_shows_the_rendered_view(page, app):
    natural = page.eval_on_selector("#view", "e => [e.naturalWidth, e.naturalHeight]")
    v = _view(app)
    assert natural == [v["width"], v["height"]]
    assert str(app.session.mesh["n_faces"]) in page.inner_text("#mesh-info")
    assert page.is_hidden("#error")
    # the page displays the image at another CSS size, so the click mapping has a scale to get right
    assert abs(_img_rect(page)["w"] - v["width"]) > 10


def test_drag_orbits_the_camera_about_the_mesh_centre(page, app):
    _reset(app, page)
    R0, target = np.array(_view(app)["R"]), (np.asarray(app.session.mesh["bounds"])).mean(axis=0)
    t0 = np.array(_view(app)["t"])
    src0 = page.get_attribute("#view", "src")
    r = _img_rect(page)
    x0, y0 = round(r["x"] + r["w"] / 2), round(r["y"] + r["h"] / 2)
    page.mouse.move(x0, y0)
    page.mouse.down()
    page.mouse.move(x0 + 25, y0, steps=2)
    page.mouse.move(x0 + 50, y0, steps=2)
    page.mouse.up()
    page.wait_for_function(f"() => document.getElementById('view').src !== {json.dumps(src0)}")
    du = 50 * _view(app)["width"] / r["w"]  # image pixels of drag
    R1, t1 = np.array(_view(app)["R"]), np.array(_view(app)["t"])
    np.testing.assert_allclose(R1, rot_x(0.0) @ rot_y(-0.01 * du) @ R0, atol=1e-12)
    # the mesh centre stays where it was in the camera frame (an orbit about it)
    np.testing.assert_allclose(R1 @ target + t1, R0 @ target + t0, atol=1e-12)
    assert page.eval_on_selector("#view", "e => e.naturalWidth") == _view(app)["width"]


def test_zoom_and_pan_buttons_move_the_camera(page, app):
    _reset(app, page)
    v0 = _view(app)
    target = np.asarray(app.session.mesh["bounds"]).mean(axis=0)
    c0 = np.array(v0["R"]) @ target + np.array(v0["t"])  # the mesh centre in the camera frame
    _orbit_clicks(page, "#zoom-in", 1)  # distance x 0.8
    v1 = _view(app)
    c1 = np.array(v1["R"]) @ target + np.array(v1["t"])
    np.testing.assert_allclose(c1, [c0[0], c0[1], 0.8 * c0[2]], rtol=0, atol=1e-12)
    _orbit_clicks(page, "#pan-right", 1)  # 40 image px at the centre's depth
    v2 = _view(app)
    c2 = np.array(v2["R"]) @ target + np.array(v2["t"])
    np.testing.assert_allclose(c2, c1 + [40 * c1[2] / v2["K"][0][0], 0, 0], rtol=0, atol=1e-12)
    # so the centre's image moves by exactly 40 px
    u1 = v1["K"][0][0] * c1[0] / c1[2] + v1["K"][0][2]
    u2 = v2["K"][0][0] * c2[0] / c2[2] + v2["K"][0][2]
    assert u2 - u1 == pytest.approx(40.0, abs=1e-9)
    np.testing.assert_array_equal(v2["R"], v0["R"])


def test_click_on_the_object_lists_the_exact_raycast_hit(page, app, scene):
    _reset(app, page)
    (u0, v0), *_ = _inner_pixels(_mask(app, scene), 1)
    # aim a quarter pixel off the pixel centre: the page must keep sub-pixel positions through its CSS scaling
    aim_u, aim_v = u0 + 0.25, v0 - 0.25
    x, y = _css_of_pixel(page, app, aim_u, aim_v)
    page.mouse.click(x, y)
    _wait_count(page, 1)
    e = _entries(page)[-1]
    u, v = float(e["u"]), float(e["v"])
    assert abs(u - aim_u) < 1e-6 and abs(v - aim_v) < 1e-6
    direct, _ = scene.call("raycast", {**_pose_args(app), "uv": [u, v]})
    assert direct["hit"]
    xyz = np.array([float(e["x"]), float(e["y"]), float(e["z"])])
    np.testing.assert_allclose(xyz, direct["xyz"], rtol=0, atol=1e-6)
    assert e["source"] == "manual"
    # the marker carries the same data and is drawn where the point projects: at the clicked (u, v)
    m = page.eval_on_selector(f".marker[data-id='{e['id']}']", "g => ({...g.dataset})")
    assert (m["u"], m["v"], m["x"], m["y"], m["z"]) == (e["u"], e["v"], e["x"], e["y"], e["z"])
    assert math.hypot(float(m["pu"]) - u, float(m["pv"]) - v) < 1e-6 and m["vis"] == "3"


def test_click_off_the_object_says_so_and_adds_nothing(page, app, scene):
    _reset(app, page)
    mask = _mask(app, scene)
    assert not mask[2, 2]
    x, y = _css_of_pixel(page, app, 2, 2)
    page.mouse.click(x, y)
    page.wait_for_selector("#message.miss")
    assert "off the object" in page.inner_text("#message")
    assert _entries(page) == []
    assert page.query_selector_all(".marker:not(.pending)") == []


def test_delete_a_point_then_undo_restores_it(page, app, scene):
    _reset(app, page)
    a, b = _inner_pixels(_mask(app, scene), 2)
    _click_pixel(page, app, *a, 1)
    _click_pixel(page, app, *b, 2)
    before = _entries(page)
    page.click(f"#kp-list li.kp[data-id='{before[0]['id']}'] button.delete")
    _wait_count(page, 1)
    assert _entries(page) == before[1:]
    page.click("#undo")
    _wait_count(page, 2)
    assert _entries(page) == before


def test_rename_a_point(page, app, scene):
    _reset(app, page)
    (u, v), *_ = _inner_pixels(_mask(app, scene), 1)
    e = _click_pixel(page, app, u, v, 1)
    box = page.locator(f"#kp-list li.kp[data-id='{e['id']}'] input.name")
    box.fill("handle_top")
    box.press("Enter")
    page.wait_for_function("() => document.querySelector('#kp-list li.kp').dataset.name === 'handle_top'")
    assert page.get_attribute(f".marker[data-id='{e['id']}']", "data-name") == "handle_top"


def test_fps_seeder_runs_from_the_page(page, app, scene):
    _reset(app, page)
    page.select_option("#seed-method", "fps")
    page.fill("#seed-n", "6")
    page.fill("#seed-seed", "3")
    page.fill("#seed-views", "8")
    page.click("#seed-run")
    _wait_count(page, 6)
    got = _entries(page)
    assert {e["source"] for e in got} == {"fps"}
    direct, _ = scene.call(
        "seed", {"mesh_id": app.session.mesh["mesh_id"], "method": "fps", "n": 6, "seed": 3, "views": 8}
    )
    want = direct["keypoints"]["keypoints"]
    assert [e["name"] for e in got] == [k["name"] for k in want]
    np.testing.assert_array_equal([[float(e[c]) for c in "xyz"] for e in got], [k["xyz"] for k in want])
    # seeded points are drawn in the current view, visible or marked hidden
    assert len(page.query_selector_all(".marker")) == sum(e.get("vis", "0") != "0" for e in got)


def test_save_writes_a_file_that_loads_and_validates_against_the_mesh(page, app, scene, mesh_path):
    _reset(app, page)
    for i, (u, v) in enumerate(_inner_pixels(_mask(app, scene), 3, seed=5)):
        _click_pixel(page, app, u, v, i + 1)
    listed = _entries(page)
    page.fill("#file-path", "kp.json")
    page.click("#save")
    page.wait_for_function("() => document.getElementById('message').textContent.startsWith('Saved')")
    ks = load_keypoints(app.out, loaded=load_mesh(mesh_path))  # raises unless valid against the mesh
    assert ks.names == [e["name"] for e in listed]
    np.testing.assert_array_equal(ks.xyz, [[float(e[c]) for c in "xyz"] for e in listed])
    assert not (app.root / "kp.json.tmp").exists()
    # and the page loads it back
    page.click("#clear")
    _wait_count(page, 0)
    page.click("#load")
    _wait_count(page, 3)
    assert [(e["name"], e["x"], e["y"], e["z"]) for e in _entries(page)] == [
        (e["name"], e["x"], e["y"], e["z"]) for e in listed
    ]


def test_page_paths_cannot_leave_the_start_folder(app, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    link = app.root / "escape"
    if not link.exists():
        link.symlink_to(outside, target_is_directory=True)
    app.post("click", {"u": 320.0, "v": 240.0})  # something to save if a path got through
    for bad in (
        "../x.json",
        "sub/../../x.json",
        str(outside / "x.json"),
        "escape/x.json",
        "notes.txt",
        "a\\..\\b.json",
    ):
        status, body = app.post("save", {"path": bad})
        assert status == 403, (bad, body)
        assert "Refused" in body["error"]
        status, _ = app.post("load", {"path": bad})
        assert status == 403, bad
    assert list(outside.iterdir()) == []


def test_request_limits_and_content_type(app):
    # a body over 1 MiB is refused from its Content-Length, before the server reads (or the client sends) it
    conn = http.client.HTTPConnection("127.0.0.1", app.port, timeout=10)
    conn.putrequest("POST", "/api/click")
    conn.putheader("Content-Type", "application/json")
    conn.putheader("Content-Length", str((1 << 20) + 1))
    conn.endheaders()
    r = conn.getresponse()
    assert r.status == 413 and "exceeds" in json.loads(r.read())["error"]
    conn.close()
    status, _ = app.post("click", None, raw=b'{"u": 1.0, "v": 2.0}' + b" " * ((1 << 20) - 20))
    assert status == 200  # exactly 1 MiB is allowed
    status, _ = app.post("click", None, ctype="text/plain", raw=b'{"u": 1, "v": 2}')
    assert status == 415
    status, _ = app.post("click", None, raw=b"not json")
    assert status == 400
    conn = http.client.HTTPConnection("127.0.0.1", app.port, timeout=10)
    conn.request("GET", "/api/state", headers={"Host": "evil.example:80"})
    assert conn.getresponse().status == 421  # DNS-rebinding guard on loopback
    conn.close()


def _orbit_clicks(page, button: str, n: int) -> None:
    rev = int(page.eval_on_selector("#view", "e => e.dataset.rev"))
    for _ in range(n):
        page.click(button)
    page.wait_for_function(f"() => Number(document.getElementById('view').dataset.rev) === {rev + n}")


def _markers(page) -> list[dict]:
    return page.eval_on_selector_all(
        ".marker", "els => els.map(e => ({...e.dataset, hidden: e.classList.contains('hidden')}))"
    )


def _check_screenshot(page, app: App, path: Path) -> list[dict]:
    """Screenshot the page; every visible marker's centre pixel has the marker colour, which the rendered view
    itself does not have there. Returns the markers."""
    page.screenshot(path=str(path))
    shot = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB).astype(int)
    src = page.get_attribute("#view", "src")
    rendered = cv2.imdecode(np.frombuffer(base64.b64decode(src.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    rendered = rendered[..., ::-1].astype(int)
    markers = _markers(page)
    for m in markers:
        if m["hidden"]:
            continue
        x, y = _css_of_pixel(page, app, float(m["pu"]), float(m["pv"]))
        px = shot[int(y), int(x)]
        assert np.abs(px - MARKER_RGB).max() <= 40, (m["name"], px)  # the marker is in the picture ...
        under = rendered[round(float(m["pv"])), round(float(m["pu"]))]
        assert np.abs(under - MARKER_RGB).max() > 60  # ... and is not a colour the render has there anyway
    return markers


def test_screenshot_shows_ten_placed_points(page, app, scene, workdir):
    _reset(app, page)
    for i, (u, v) in enumerate(_inner_pixels(_mask(app, scene), 10, margin=8, seed=1)):
        _click_pixel(page, app, u, v, i + 1)
    markers = _check_screenshot(page, app, workdir / "annotate_front.png")
    assert len(markers) == 10 and all(m["vis"] == "3" for m in markers)
    # turned 45 degrees: the same ten points, re-projected, some of them now hidden behind the object
    _orbit_clicks(page, "#orbit-right", 3)
    markers = _check_screenshot(page, app, workdir / "annotate.png")
    assert len(markers) == 10
    if os.environ.get("KEYLOC_WRITE_DOCS"):
        shutil.copy(workdir / "annotate.png", REPO / "docs" / "annotate.png")


def test_placed_points_are_reprojected_in_each_new_view_with_hidden_ones_marked(page, app, scene):
    _reset(app, page)
    page.select_option("#seed-method", "fps")
    page.fill("#seed-n", "8")
    page.fill("#seed-seed", "0")
    page.fill("#seed-views", "8")
    page.click("#seed-run")
    _wait_count(page, 8)
    _orbit_clicks(page, "#orbit-left", 6)  # 90 degrees
    v = _view(app)
    entries = _entries(page)
    xyz = [[float(e[c]) for c in "xyz"] for e in entries]
    direct, _ = scene.call(
        "project", {**_pose_args(app), "width": v["width"], "height": v["height"], "points": xyz}
    )
    markers = {m["id"]: m for m in _markers(page)}
    for e, uv, vis in zip(entries, direct["uv"], direct["vis"]):
        assert int(e["vis"]) == vis
        if vis == 0:
            assert e["id"] not in markers
            continue
        m = markers[e["id"]]
        assert (float(m["pu"]), float(m["pv"])) == (uv[0], uv[1])
        assert m["hidden"] == (vis in (1, 2))
    vis_codes = set(direct["vis"])
    assert 3 in vis_codes and 2 in vis_codes  # the view shows both kinds


def test_bad_mesh_gives_a_readable_message_on_the_page(browser, scene_service, tmp_path):
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    a = App(scene_service, bad, tmp_path)
    try:
        pg = browser.new_page(viewport=VIEWPORT)
        pg.goto(a.url)
        pg.wait_for_selector("#error:not([hidden])")
        text = pg.inner_text("#error-text")
        assert text.startswith("Cannot load the mesh") and "broken.ply" in text
        assert "Traceback" not in pg.content()
        pg.close()
    finally:
        a.close()


def test_lost_scene_server_gives_a_readable_message_on_the_page(
    browser, service_factory, mesh_path, tmp_path
):
    sp = service_factory("scene_server")
    a = App(sp.endpoint, mesh_path, tmp_path)
    try:
        pg = browser.new_page(viewport=VIEWPORT)
        pg.goto(a.url)
        pg.wait_for_function("() => document.getElementById('view').naturalWidth > 0")
        # the first render (GL start-up) is slow; after it, a short deadline keeps the test quick
        a.session.op_timeout_s = 1.0
        a.session.client().retries = 1
        sp.kill()
        pg.click("#orbit-right")
        pg.wait_for_selector("#error:not([hidden])")
        assert "does not answer" in pg.inner_text("#error-text")
        assert "Traceback" not in pg.content()
        pg.close()
    finally:
        a.close()


def test_cli_accepts_the_compose_flags():
    from clients.cli import build_parser

    args = build_parser().parse_args(
        "annotate --mesh /data/model.ply --out /data/keypoints.json --scene tcp://scene:5555 --host 0.0.0.0 "
        "--port 8765".split()
    )
    assert (args.mesh, args.out, args.scene, args.host, args.port) == (
        "/data/model.ply",
        "/data/keypoints.json",
        "tcp://scene:5555",
        "0.0.0.0",
        8765,
    )
    assert args.units == "auto" and not args.no_browser
    d = build_parser().parse_args(["annotate", "--mesh", "m.obj", "--out", "k.json"])
    assert (d.host, d.port, d.scene) == ("127.0.0.1", 8765, None)


def test_cli_starts_its_own_scene_server_prints_the_url_and_stops_cleanly(mesh_path, workdir):
    proc = subprocess.Popen(
        [sys.executable, "-m", "clients.cli", "annotate", "--mesh", str(mesh_path), "--out", "cli_kp.json"]
        + ["--port", "0", "--no-browser"],
        cwd=workdir,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    scene_ep = url = None
    try:
        for line in proc.stdout:
            if line.startswith("annotate: scene server "):
                scene_ep = line.split()[3]
                assert "started here" in line
            if line.startswith("annotate: open "):
                url = line.split()[2]
                break
        assert scene_ep and scene_ep.startswith("tcp://127.0.0.1:")
        assert url and url.startswith("http://127.0.0.1:")
        host, port = url[len("http://") :].rstrip("/").split(":")
        conn = http.client.HTTPConnection(host, int(port), timeout=30)
        conn.request("GET", "/")
        r = conn.getresponse()
        assert r.status == 200 and b"keyloc annotate" in r.read()
        conn.request("GET", "/api/state")
        r = conn.getresponse()
        state = json.loads(r.read())
        assert (
            r.status == 200
            and state["mesh"]["n_faces"] > 0
            and state["image"]["src"].startswith("data:image/png")
        )
        conn.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    # the scene server it started is gone too
    with Client(scene_ep, retries=1) as c, pytest.raises(ServiceTimeout):
        c.ping(timeout_s=0.5)
