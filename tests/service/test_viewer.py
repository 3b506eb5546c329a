"""The web viewer and the picture routes it shows (bev.png, camera images, world scenes), against one real
server that requires an API key.

The API tests use httpx; the browser tests drive Debian chromium with Playwright, open a fresh page each
(so each also goes through the page's key prompt) and are skipped where chromium is missing. Scenes are
content-addressed, so a seed generated twice is one cached scene.
"""

from __future__ import annotations

import base64
import hashlib
import io
import os
import re
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image
from support import ServerProcess, error_of, lidar_scene, upload

from drivepi.clients.wire import Camera, decode_occupancy, encode_scene
from drivepi.model.world import generate_scene
from drivepi.model.world.render import DEFAULT_Z_MIN, LEGEND_WIDTH, Z_MIN, bev_image

try:
    from playwright import sync_api
except ImportError:  # the dev extra is not installed: the browser tests skip, the API tests still run
    sync_api = None

CHROMIUM = Path("/usr/bin/chromium")
API_KEY = "viewer-test-key"
SEED = 3
VIEWPORT = {"width": 1280, "height": 720}
NARROW = {"width": 420, "height": 860}  # a phone held upright
# The docs' screenshot is refreshed only on request (DRIVEPI_UPDATE_SCREENSHOT=1), so a test run leaves the
# tree clean; otherwise the screenshot is taken and checked in a temporary folder.
DOCS_SCREENSHOT = Path(__file__).resolve().parents[2] / "docs" / "viewer.png"
QUESTION = "Predict the future 6-frame trajectory of the ego car in the last."
MAX_TOKENS = 16
BEV_SIZE = (600 + LEGEND_WIDTH, 600)


@pytest.fixture(scope="module")
def server():
    with ServerProcess("--no-warmup", "--api-key", API_KEY) as process:
        yield process


@pytest.fixture(scope="module")
def client(server):
    with server.client(headers={"Authorization": f"Bearer {API_KEY}"}) as client:
        yield client


@pytest.fixture(scope="module")
def world_scene(client):
    """(scene id, wire Scene) of the world scene of SEED, generated through the API."""
    scene, _truth = generate_scene(SEED)
    response = client.post("/v1/world/scenes", json={"seed": SEED})
    assert response.status_code in (200, 201), response.text
    return response.json()["scene_id"], scene


def png(response: httpx.Response) -> np.ndarray:
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "image/png"
    image = Image.open(io.BytesIO(response.content))
    assert image.format == "PNG" and image.size == BEV_SIZE
    return np.asarray(image.convert("RGB"))


# ------------------------------------------------------------------------------------------ API


def test_world_scenes_are_stored_like_uploads_of_their_body(client, world_scene):
    sid, scene = world_scene
    assert sid == hashlib.sha256(encode_scene(scene)).hexdigest()
    again = client.post("/v1/world/scenes", json={"seed": SEED})
    assert again.status_code == 200 and again.json()["scene_id"] == sid and again.json()["seed"] == SEED
    assert again.headers["location"] == f"/v1/scenes/{sid}"
    status = client.get(f"/v1/scenes/{sid}").json()
    assert status["num_cameras"] == 6 and status["cameras"] == [cam.name for cam in scene.cameras]
    for body, field in (({"seed": -1}, "seed"), ({"seed": 2**63}, "seed"), ({"seed": "three"}, "seed"),
                        ({}, "seed"), ({"seed": 1, "size": 2}, "size")):
        error_of(client.post("/v1/world/scenes", json=body), 422, field)


def test_camera_images_are_the_uploaded_bytes(client, world_scene):
    sid, scene = world_scene
    for cam in scene.cameras:
        response = client.get(f"/v1/scenes/{sid}/cameras/{cam.name}")
        assert response.status_code == 200 and response.headers["content-type"] == "image/jpeg"
        assert response.content == cam.image
    error = error_of(client.get(f"/v1/scenes/{sid}/cameras/CAM_ROOF"), 404, "CAM_ROOF")
    assert error["type"] == "camera_not_found" and "CAM_FRONT" in error["message"]
    error_of(client.get(f"/v1/scenes/{'0' * 64}/cameras/CAM_FRONT"), 404)
    # A PNG camera comes back as PNG, under a name of the uploader's choosing.
    out = io.BytesIO()
    Image.new("RGB", (64, 32), (200, 30, 30)).save(out, format="PNG")
    intrinsics = np.array([[40.0, 0, 32], [0, 40.0, 16], [0, 0, 1]])
    scene = lidar_scene(31)
    scene.cameras = [Camera("roof cam", out.getvalue(), intrinsics, np.eye(4))]
    response = client.get(f"/v1/scenes/{upload(client, scene)}/cameras/roof cam")
    assert response.headers["content-type"] == "image/png" and response.content == out.getvalue()


def test_bev_png_draws_the_predicted_occupancy_and_trajectory(client, world_scene):
    sid, _scene = world_scene
    occupancy = decode_occupancy(client.get(f"/v1/scenes/{sid}/occupancy", params={"encoding": "dense"}).content)
    trajectory = np.array(client.get(f"/v1/scenes/{sid}/trajectory", params={"seed": 0}).json()["waypoints"])
    for band in ({}, {"z_min": Z_MIN}, {"z_min": -0.2, "z_max": 0.2}):
        picture = png(client.get(f"/v1/scenes/{sid}/bev.png", params=band))
        # By default the band starts above the ground layer; the plan drawn is the trajectory route's default.
        expected = bev_image(occupancy.labels, occupancy.flow, trajectory, **{"z_min": DEFAULT_Z_MIN, **band})
        # The JSON trajectory is rounded to 0.1 mm, which can move a line by a pixel: compare nearly all pixels.
        assert (picture[:, :600] == expected).all(axis=-1).mean() > 0.995, band
        legend = picture[:, 600:]
        assert legend.std() > 20, "the legend panel is blank"


def test_bev_png_height_band_is_validated(client, world_scene):
    sid, _scene = world_scene
    url = f"/v1/scenes/{sid}/bev.png"
    for params, field in (({"z_min": 2.0, "z_max": 1.0}, "z_min"), ({"z_min": 1.0, "z_max": 1.0}, "z_min"),
                          ({"z_min": -3}, "z_min"), ({"z_min": 5.4}, "z_min"), ({"z_max": 9}, "z_max"),
                          ({"z_max": -1}, "z_max"), ({"z_min": "low"}, "z_min"), ({"seed": -1}, "seed")):
        error = error_of(client.get(url, params=params), 422, field)
        assert error["type"] == "invalid_parameter"
    error_of(client.get(f"/v1/scenes/{'0' * 64}/bev.png"), 404)
    error_of(httpx.get(f"{client.base_url}{url}"), 401)  # no key


def test_viewer_page_is_served_open_and_loads_nothing_from_elsewhere(server, client):
    page = httpx.get(f"{server.url}/")  # no key: the page asks for it itself
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assets = re.findall(r'(?:src|href)="([^"]+)"', page.text)
    assert sorted(assets) == ["/static/viewer.css", "/static/viewer.js"]
    for asset in assets:
        response = httpx.get(f"{server.url}{asset}")
        assert response.status_code == 200 and response.content
        assert not re.search(r"https?://", response.text), f"{asset} refers to another host"
    assert httpx.get(f"{server.url}/static/nothing.js").status_code == 404


# ------------------------------------------------------------------------------------------ browser


@pytest.fixture(scope="module")
def browser():
    if sync_api is None:
        pytest.skip("the viewer's browser tests need playwright (the dev extra)")
    if not CHROMIUM.exists():
        pytest.skip("the viewer's browser tests need Debian chromium at /usr/bin/chromium "
                    "(CI installs it from .ci/apt-packages)")
    with sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=[
            "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync"])
        yield browser
        browser.close()


@pytest.fixture
def page(browser, server):
    context = browser.new_context(viewport=VIEWPORT)
    page = context.new_page()
    # The first picture of a scene waits for its prefill, and answers decode, on two shared CPU cores.
    page.set_default_timeout(60_000)
    sync_api.expect.set_options(timeout=60_000)
    page.goto(server.url + "/")
    yield page
    context.close()


def enter_key(page, key: str = API_KEY) -> None:
    page.locator("#key-form").wait_for(state="visible")
    page.fill("#key-input", key)
    page.click("#key-form button")


def open_viewer(page) -> None:
    enter_key(page)
    sync_api.expect(page.locator("#model-card")).to_contain_text("drivepi-")


def generate(page, seed: int = SEED) -> None:
    page.fill("#seed-input", str(seed))
    page.click("#generate-button")
    page.wait_for_function("document.querySelector('#bev').naturalWidth > 0")


def slide(page, selector: str, value: float) -> None:
    """Move a range input as a user would: input events while dragging, change on release."""
    page.eval_on_selector(selector, "(el, v) => { el.value = v; el.dispatchEvent(new Event('input')); "
                                    "el.dispatchEvent(new Event('change')); }", str(value))


def image_of(page, selector: str) -> Image.Image:
    """The picture an <img> shows, read back through the page (its src is a blob URL)."""
    data_url = page.evaluate("""async (selector) => {
        const blob = await (await fetch(document.querySelector(selector).src)).blob();
        return await new Promise((done) => { const r = new FileReader(); r.onload = () => done(r.result);
                                              r.readAsDataURL(blob); });
    }""", selector)
    return Image.open(io.BytesIO(base64.b64decode(data_url.split(",", 1)[1])))


def test_the_page_asks_for_the_api_key_and_says_when_it_is_wrong(page):
    sync_api.expect(page.locator("#model-card")).to_have_text("API key needed")
    enter_key(page, "not-the-key")
    sync_api.expect(page.locator("#error")).to_be_visible()
    sync_api.expect(page.locator("#error-title")).to_have_text("401 unauthorized")
    sync_api.expect(page.locator("#key-form")).to_be_visible()
    enter_key(page)
    sync_api.expect(page.locator("#model-card")).to_contain_text("drivepi-tiny on cpu")
    sync_api.expect(page.locator("#key-form")).to_be_hidden()
    sync_api.expect(page.locator("#error")).to_be_hidden()


def test_a_generated_scene_shows_its_bev_and_six_cameras(page):
    open_viewer(page)
    generate(page)
    scene, _truth = generate_scene(SEED)
    sid = hashlib.sha256(encode_scene(scene)).hexdigest()  # stored like an upload of the same body
    sync_api.expect(page.locator("#scene-info")).to_contain_text(f"scene {sid} (seed {SEED}): ")
    cameras = page.locator("#cameras img")
    sync_api.expect(cameras).to_have_count(6)
    page.wait_for_function("[...document.querySelectorAll('#cameras img')].every(i => i.complete && i.naturalWidth)")
    names = [cameras.nth(i).get_attribute("alt") for i in range(6)]
    assert names == ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]
    front = next(cam for cam in scene.cameras if cam.name == "CAM_FRONT")
    assert image_of(page, "#cameras img[alt=CAM_FRONT]").size == Image.open(io.BytesIO(front.image)).size

    sync_api.expect(page.locator("#bev")).to_have_attribute("data-band", "0.2,5.4")  # the API's default band
    above = image_of(page, "#bev")
    assert above.format == "PNG" and above.size == (790, 600)
    # The height slicer: moving "lowest" down to the grid's bottom asks for a picture with the ground.
    slide(page, "#z-min", -1)
    sync_api.expect(page.locator("#z-min-value")).to_have_text("-1.0 m")
    sync_api.expect(page.locator("#bev")).to_have_attribute("data-band", "-1,5.4")
    full = image_of(page, "#bev")
    assert full.size == (790, 600) and np.asarray(full).tobytes() != np.asarray(above).tobytes()
    # "highest" moved below "lowest" pushes it down: the band stays one voxel or more (here the ground layer).
    slide(page, "#z-min", 1.0)
    slide(page, "#z-max", 0.2)
    sync_api.expect(page.locator("#bev")).to_have_attribute("data-band", "-0.2,0.2")
    sync_api.expect(page.locator("#error")).to_be_hidden()


def test_before_any_scene_the_page_shows_no_picture_and_fits_a_phone(browser, server):
    context = browser.new_context(viewport=NARROW)
    page = context.new_page()
    page.set_default_timeout(60_000)
    try:
        page.goto(server.url + "/")
        open_viewer(page)
        # No broken-image icon: the BEV is hidden until there is a scene, and the page says why.
        sync_api.expect(page.locator("#bev")).to_be_hidden()
        sync_api.expect(page.locator("#bev-status")).to_have_text("No scene yet.")
        assert_fits(page)
        generate(page)
        sync_api.expect(page.locator("#scene-info")).to_contain_text("(seed 3)")
        sync_api.expect(page.locator("#bev")).to_be_visible()
        assert_fits(page)
        # One column: the picture is under the chat, as wide as the page allows.
        bev, chat = page.locator("#bev").bounding_box(), page.locator("#ask-form").bounding_box()
        assert bev["y"] > chat["y"] and bev["width"] > NARROW["width"] * 0.8
    finally:
        context.close()


def assert_fits(page) -> None:
    """Nothing sticks out to the right of a narrow window (no sideways scrolling)."""
    width = page.evaluate("document.documentElement.scrollWidth")
    assert width <= NARROW["width"], f"the page is {width} px wide in a {NARROW['width']} px window"
    overflowing = page.evaluate("""(limit) => [...document.querySelectorAll('body *')]
        .filter((el) => el.getClientRects().length && el.getBoundingClientRect().right > limit + 0.5)
        .map((el) => el.id || el.tagName)""", NARROW["width"])
    assert not overflowing, overflowing


def test_an_uploaded_scene_file_is_stored_and_drawn(page, tmp_path):
    open_viewer(page)
    body = encode_scene(lidar_scene(77))
    path = tmp_path / "lidar_only.msgpack"
    path.write_bytes(body)
    page.set_input_files("#scene-file", str(path))
    sync_api.expect(page.locator("#scene-info")).to_contain_text(f"scene {hashlib.sha256(body).hexdigest()} "
                                                                 "(lidar_only.msgpack): 2000 LiDAR points, 0 cameras")
    sync_api.expect(page.locator("#cameras")).to_contain_text("no cameras")
    page.wait_for_function("document.querySelector('#bev').naturalWidth > 0")


def test_bad_input_shows_the_api_error_with_its_field(page, tmp_path):
    open_viewer(page)
    page.fill("#seed-input", "-1")
    page.click("#generate-button")
    sync_api.expect(page.locator("#error-title")).to_have_text("422 invalid_parameter")
    sync_api.expect(page.locator("#error-message")).to_contain_text("seed: Input should be greater than or equal to 0")
    path = tmp_path / "broken.msgpack"
    path.write_bytes(b"\x93not a scene")
    page.set_input_files("#scene-file", str(path))
    sync_api.expect(page.locator("#error-title")).to_have_text("400 malformed_body")
    sync_api.expect(page.locator("#error-message")).to_contain_text("body:")


def ask_and_record(page, question: str = QUESTION, max_tokens: int = MAX_TOKENS) -> list[int]:
    """Ask in the chat box; the lengths the answer showed as it grew, until the stream's end was shown."""
    page.evaluate("""() => {
        window.answerLengths = [];
        new MutationObserver(() => {
            const answers = document.querySelectorAll('#transcript .a');
            if (answers.length) window.answerLengths.push(answers[answers.length - 1].textContent.length);
        }).observe(document.querySelector('#transcript'), {childList: true, subtree: true, characterData: true});
    }""")
    page.fill("#question", question)
    page.fill("#max-tokens", str(max_tokens))
    page.click("#ask-button")
    sync_api.expect(page.locator("#transcript .details").last).to_contain_text("tokens (prompt")
    return page.evaluate("window.answerLengths")


def test_a_question_streams_its_answer_token_by_token(page, server):
    open_viewer(page)
    generate(page)
    lengths = ask_and_record(page)
    partial = sorted({n for n in lengths if n > 0})
    assert len(partial) >= 3, f"the answer did not grow while streaming: {lengths}"
    assert lengths == sorted(lengths), "the answer shrank while streaming"
    # What the page shows is what the API answers (greedy decoding is deterministic).
    sid = page.locator("#scene-info").inner_text().split()[1]
    with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {API_KEY}"}, timeout=60) as client:
        answer = client.post(f"/v1/scenes/{sid}/answer", json={"question": QUESTION, "max_new_tokens": MAX_TOKENS})
    assert answer.status_code == 200, answer.text
    assert page.locator("#transcript .a").last.inner_text() == answer.json()["text"]
    sync_api.expect(page.locator("#transcript .details").last).to_contain_text(
        f"{answer.json()['finish_reason']}, {answer.json()['usage']['completion_tokens']} tokens")


def test_screenshot_for_the_docs(page, tmp_path):
    open_viewer(page)
    generate(page)
    page.wait_for_function("[...document.querySelectorAll('#cameras img')].every(i => i.complete && i.naturalWidth)")
    ask_and_record(page, "What is the safe action of the ego car?", 12)
    screenshot = DOCS_SCREENSHOT if os.environ.get("DRIVEPI_UPDATE_SCREENSHOT") == "1" else tmp_path / "viewer.png"
    page.screenshot(path=str(screenshot))
    picture = Image.open(screenshot)
    assert picture.format == "PNG" and picture.size == (VIEWPORT["width"], VIEWPORT["height"])
    pixels = np.asarray(picture.convert("RGB"), dtype=np.float64)
    assert pixels.std() > 20, "the screenshot is (nearly) blank"
    # The camera row and the BEV are drawn, not placeholders: each region has detail of its own.
    cameras = page.locator("#cameras").bounding_box()
    bev = page.locator("#bev").bounding_box()
    for box in (cameras, bev):
        region = pixels[int(box["y"]):int(box["y"] + box["height"]), int(box["x"]):int(box["x"] + box["width"])]
        assert region.size and region.std() > 10, box
