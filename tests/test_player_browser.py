"""The demo's player page in a real browser: headless Chromium with software WebGL.

The demo is run once (a fresh workspace), its out/demo/index.html opened from disk; the page
draws three moments (the wide-open viseme at full weight, a closed one, a moment between two
keyframes), each compared with the render stage's frame at that moment; no console error; the
speech plays to its end; the page's frame rate is measured and printed (a figure, not a test:
speed is the benches' to judge). Needs Debian's chromium and the playwright package (the dev
extra); skipped where either is missing, except in CI, which installs both.
"""

from __future__ import annotations

import base64
import contextlib
import functools
import http.server
import io
import json
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tests.demo_runs import run_to_end
from tests.paths import ROOT
from visemesh.rendering.gltf import animation_weights
from visemesh.rendering.player import pixels_in_frame, read_player_data

pytestmark = pytest.mark.slow

CHROMIUM_ARGS = [
    "--use-angle=swiftshader",  # software WebGL: CI has no GPU
    "--enable-unsafe-swiftshader",
    "--autoplay-policy=no-user-gesture-required",
    "--no-sandbox",  # CI runs as root
]
PAGE_MB_MAX = 15.0  # the bound on the page and what it loads
THREE = ROOT / ".venv" / "node" / "node_modules" / "three"  # npm three, pinned in .ci/run


def chromium() -> str | None:
    return os.environ.get("VISEMESH_CHROMIUM") or shutil.which("chromium")


def need_browser() -> None:
    missing = []
    if chromium() is None:
        missing.append("Debian's chromium (apt-get install chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        missing.append("playwright (pip install -e '.[dev]')")
    if missing:
        if os.environ.get("CI") == "true":
            pytest.fail("CI must install " + " and ".join(missing))
        pytest.skip("the browser test needs " + " and ".join(missing))


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory) -> Path:
    need_browser()
    workspace = tmp_path_factory.mktemp("ws")
    run_to_end(workspace)
    return workspace / "out" / "demo"


@pytest.fixture(scope="module")
def browser(demo_out):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium_ = p.chromium.launch(executable_path=chromium(), args=CHROMIUM_ARGS)
        yield chromium_
        chromium_.close()


def _tab(browser, **options):
    """A new tab, and the list its console errors and uncaught exceptions go to."""
    tab = browser.new_page(**options)
    problems: list[str] = []
    tab.on("console", lambda m: m.type == "error" and problems.append(m.text))
    tab.on("pageerror", lambda e: problems.append(str(e)))
    return tab, problems


@pytest.fixture(scope="module")
def page(browser, demo_out):
    tab, problems = _tab(browser, viewport={"width": 1400, "height": 1000})
    start = time.perf_counter()
    tab.goto((demo_out / "index.html").as_uri())
    tab.wait_for_function("document.body.dataset.ready", timeout=60000)
    opened_s = time.perf_counter() - start
    assert tab.evaluate("document.body.dataset.ready") == "yes", tab.inner_text("#error")
    print(f"\nplayer page ready {opened_s:.2f} s after opening it from disk")
    yield tab, problems
    tab.close()


def _png(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), np.float64)


def _moments(demo_out: Path) -> dict[str, int]:
    """Frame indices: the wide-open viseme at its fullest, the closed lips' at theirs, and
    the frame whose largest weight is nearest 0.5 (between two keyframes)."""
    names, weights = animation_weights((demo_out / "animation.glb").read_bytes())
    return {
        "wide open (aa)": int(np.argmax(weights[:, names.index("aa")])),
        "closed (PP)": int(np.argmax(weights[:, names.index("PP")])),
        "between keyframes": int(np.argmin(np.abs(weights.max(axis=1) - 0.5))),
    }


def _psnr_over_face(ours: np.ndarray, frame: np.ndarray) -> float:
    from scipy.ndimage import binary_erosion

    face = binary_erosion(frame.sum(axis=2) > 0, iterations=2)  # the background is black
    mse = float(((ours - frame)[face] ** 2).mean())
    return 10 * np.log10(255.0**2 / max(mse, 1e-12))


def test_the_page_and_what_it_loads_fit_in_15_mb(demo_out):
    need_browser()
    files = ["index.html", "player.js", "player_data.js"]
    total = sum((demo_out / f).stat().st_size for f in files) / 1e6
    print(f"\nplayer page with its data: {total:.1f} MB")
    assert total <= PAGE_MB_MAX


def test_the_page_shows_the_render_stages_frames(page, demo_out):
    tab, problems = page
    for name, frame in _moments(demo_out).items():
        url = tab.evaluate(f"window.visemeshPlayer.showAt({frame} / window.VISEMESH_DATA.fps)")
        ours = _png(base64.b64decode(url.split(",", 1)[1]))
        theirs = _png((demo_out / "frames" / f"frame_{frame:05d}.png").read_bytes())
        assert ours.shape == theirs.shape
        psnr = _psnr_over_face(ours, theirs)
        print(f"{name}: frame {frame}, page vs render {psnr:.1f} dB over the face")
        assert psnr >= 30.0, (name, frame, psnr)
    assert problems == []


def test_the_speech_plays_to_its_end_and_the_frame_rate_is_measured(page):
    tab, problems = page
    fps = tab.evaluate("window.visemeshPlayer.measureFps(2)")
    print(f"\nplayer page: {fps:.1f} frames/s at 512x512 (software WebGL)")
    assert fps > 0
    duration = tab.evaluate("window.visemeshPlayer.duration")
    tab.evaluate(
        "new Promise((done) => { const a = window.visemeshPlayer.audio;"
        " a.addEventListener('ended', done, { once: true }); a.currentTime = 0; a.play(); })"
    )
    reached = tab.evaluate("window.visemeshPlayer.audio.currentTime")
    assert reached == pytest.approx(duration, abs=0.05)
    assert problems == []


def _player_data(demo_out: Path) -> dict:
    return read_player_data(demo_out / "player_data.js")


def _lips_in_frame(demo_out: Path, viseme: str, data: dict) -> np.ndarray:
    """(20, 2) pixel columns and rows of the viseme's lip landmarks (48-67) in the frame."""
    points = json.loads((demo_out / "meshes" / f"{viseme}.landmarks.json").read_text())["points"]
    return pixels_in_frame(np.array([points[str(i)] for i in range(48, 68)]), data)


def _mouth_masks(demo_out: Path, viseme: str, data: dict) -> dict[str, np.ndarray]:
    """Where the mouth is in the frame: "opening", inside the inner lip contour (60-67: the
    teeth, tongue and cavity the glb's pooled colours are for), and "lips too", inside the
    outer contour (48-59), which the neutral's lip texels colour."""
    from PIL import Image, ImageDraw

    px = _lips_in_frame(demo_out, viseme, data)
    masks = {}
    for name, ring in (("opening", px[12:]), ("lips too", px[:12])):
        image = Image.new("L", tuple(data["size"]), 0)
        ImageDraw.Draw(image).polygon([tuple(p) for p in ring], fill=1)
        masks[name] = np.asarray(image, bool)
    return masks


@pytest.fixture(scope="module")
def three_page(browser, demo_out, tmp_path_factory):
    """The glb in three.js (npm three r187), served from a local folder: module scripts and
    fetch do not work from disk."""
    if not (THREE / "build" / "three.module.js").is_file():
        if os.environ.get("CI") == "true":
            pytest.fail(
                f"CI must install three (npm install --prefix .venv/node three@0.187.0): {THREE}"
            )
        pytest.skip("the three.js check needs npm's three in .venv/node/node_modules")
    site = tmp_path_factory.mktemp("site")
    (site / "index.html").write_bytes((ROOT / "tests" / "browser" / "three_glb.html").read_bytes())
    (site / "three").symlink_to(THREE, target_is_directory=True)
    (site / "animation.glb").write_bytes((demo_out / "animation.glb").read_bytes())
    data = _player_data(demo_out)
    setup = {k: data[k] for k in ("projection", "view", "size")}
    (site / "setup.json").write_text(json.dumps(setup))
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(site))
    handler.log_message = lambda *a: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        tab, problems = _tab(browser)
        tab.goto(f"http://127.0.0.1:{server.server_port}/index.html")
        tab.wait_for_function("document.body.dataset.ready", timeout=60000)
        assert tab.evaluate("document.body.dataset.ready") == "yes", problems
        yield tab, problems, data
        tab.close()
    finally:
        server.shutdown()


def test_three_js_shows_the_glb_as_the_render_does(three_page, demo_out):
    """A viewer that blends geometry only, with the glb's one texture: the face within 30 dB of
    the render's frames, the wide-open mouth's opening (teeth, tongue, cavity: their pooled
    colours) within 26; the lips, the neutral's texels in the glb, are printed beside it."""
    tab, problems, data = three_page
    _, weights = animation_weights((demo_out / "animation.glb").read_bytes())
    for name, frame in _moments(demo_out).items():
        url = tab.evaluate(f"window.show({json.dumps([float(w) for w in weights[frame]])})")
        ours = _png(base64.b64decode(url.split(",", 1)[1]))
        theirs = _png((demo_out / "frames" / f"frame_{frame:05d}.png").read_bytes())
        face = _psnr_over_face(ours, theirs)
        line = f"{name}: frame {frame}, three.js vs render {face:.1f} dB over the face"
        assert face >= 30.0, line
        if name.startswith("wide open"):
            for region, mask in _mouth_masks(demo_out, "aa", data).items():
                mse = float(((ours - theirs)[mask] ** 2).mean())
                line += f", {10 * np.log10(255.0**2 / max(mse, 1e-12)):.1f} dB over the {region}"
                if region == "opening":
                    assert 10 * np.log10(255.0**2 / max(mse, 1e-12)) >= 26.0, line
        print(line)
    assert problems == []


def test_the_scrubber_seeks_and_the_space_bar_plays(page):
    tab, problems = page
    duration = tab.evaluate("window.visemeshPlayer.duration")
    box = tab.locator("#track").bounding_box()
    tab.mouse.click(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.5)
    at = tab.evaluate("window.visemeshPlayer.audio.currentTime")
    assert at == pytest.approx(duration / 2, abs=duration * 0.02)
    tab.keyboard.press("Space")
    assert tab.evaluate("window.visemeshPlayer.audio.paused") is False
    tab.keyboard.press("Space")
    assert tab.evaluate("window.visemeshPlayer.audio.paused") is True
    # the button follows the audio's "pause" event, which comes after the key press returns
    tab.wait_for_function("document.getElementById('play').textContent === 'Play'", timeout=5000)
    assert tab.inner_text("#play") == "Play"
    assert problems == []


@contextlib.contextmanager
def _live_page(browser, demo_out):
    """The demo's page in live mode, served by a live server and connected to it:
    (server, tab, console problems)."""
    from visemesh.rendering.live_server import LiveServer
    from visemesh.speech.visemes import inventory_table

    visemes = inventory_table("mpeg4")[0]
    server = LiveServer(demo_out, {"fps": 30.0, "interpolation": "sine", "visemes": visemes})
    server.start()
    tab, problems = _tab(browser, viewport={"width": 1200, "height": 900})
    try:
        tab.goto(server.url)
        tab.wait_for_function("document.body.dataset.ready", timeout=60000)
        assert tab.evaluate("document.body.dataset.ready") == "yes", tab.inner_text("#error")
        tab.wait_for_function("window.visemeshLive && window.visemeshLive.state === 'connected'")
        yield server, tab, problems
    finally:
        server.stop()
        tab.close()


def test_the_live_page_shows_the_cues_of_a_recording_streamed_to_it(browser, demo_out):
    """`visemesh live`'s page: served by the live server, connected to it, answering each cue;
    the face's weights follow the cues (the last cue's viseme alone after the stream)."""
    from tests.conftest import shared_data
    from visemesh.devices.audio_input import file_blocks
    from visemesh.speech.live_take import run_take
    from visemesh.speech.visemes import inventory_table

    audio = shared_data(
        "speech", "pocketsphinx-librivox", "sense_and_sensibility_01_austen_64kb-0880.wav"
    )
    table = inventory_table("mpeg4")[2]
    with _live_page(browser, demo_out) as (server, tab, problems):
        take = run_take(
            file_blocks(audio, realtime=True), table, on_cue=server.send, on_start=server.begin
        )
        tab.wait_for_timeout(300)
        shown = tab.evaluate(
            "Array.from(window.visemeshLive.weights(window.visemeshLive.now() + 200))"
        )
        names = tab.evaluate("window.visemeshLive.face.names")
        server.end()
        tab.wait_for_function("window.visemeshLive.state === 'ended'")
        label = tab.inner_text("#time")
    assert take.cues and len(server.acks) == len(take.cues)  # the page answered every cue
    latencies = [
        a["received_ms"] - (server.start_ms + server.cues[a["id"]]["time_s"] * 1000)
        for a in server.acks
    ]
    print(f"\nlive page: {len(latencies)} cues, latency p50 {np.median(latencies):.0f} ms")
    assert min(latencies) > 0 and "latency" in label
    # after the stream the face shows the last cue's viseme alone
    assert max(shown) == pytest.approx(1.0) and sum(shown) == pytest.approx(1.0)
    assert names[int(np.argmax(shown))] == take.cues[-1]["viseme"]
    assert problems == []


def test_the_live_page_holds_every_closure_at_full_weight_however_soon_the_next_cue_comes(
    browser, demo_out
):
    """The closures-guaranteed rule on the page: a closure's viseme reaches its full weight and
    stays a frame before the next cue's ease begins, even when that cue arrived 5 ms after it
    (cues come 20-26 a second, closer than the 33 ms frame)."""
    with _live_page(browser, demo_out) as (_, tab, problems):
        # cues as the socket delivers them, in the page's future, sampled as frames would be
        samples = tab.evaluate(
            """() => {
              const live = window.visemeshLive, names = live.face.names;
              const t0 = live.now() + 60000;
              const cue = (viseme, at, closure) =>
                live.queue.push({ index: names.indexOf(viseme), at: t0 + at, closure });
              cue("aa", 0, false);
              cue("PP", 100, true);
              cue("E", 105, false);
              const out = [];
              for (let t = 0; t <= 300; t += 2) {
                const w = live.weights(t0 + t);
                out.push([t, w[names.indexOf("PP")], w[names.indexOf("E")]]);
              }
              return { frameMs: live.frameMs, out };
            }"""
        )
    frame_ms = samples["frameMs"]
    closed = [t for t, pp, _ in samples["out"] if pp >= 1 - 1e-6]
    # full weight from one frame after the closure's cue for a frame, then the next viseme's
    assert closed and closed[0] <= 100 + frame_ms + 2
    assert closed[-1] - closed[0] >= frame_ms - 2
    assert samples["out"][-1][2] == pytest.approx(1.0)
    assert problems == []
