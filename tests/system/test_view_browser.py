"""``positioner view`` in a real browser (issue 18): Debian's chromium, headless, driven by
playwright, reads the page of a live lockstep run over Zenoh and of a recording.

What is checked is what a person watching sees: the numbers of the status panel (text) change
and agree with what went over the bus (the run's own recording, which its logger wrote from
the bus, holds each value shown, to the page's rounding), the Rerun viewer under them has
started and its canvas is not blank (pixel spread of a screenshot), and on a recording the
slider moves the clock and the numbers to the recorded values at that time.

Without /usr/bin/chromium or the playwright package the tests skip and say which is missing.
"""

from __future__ import annotations

import io
import selectors
import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest
from conftest import POSITIONER, assert_one_line_error, find_node, run_cli, start_run, wait_for_data

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.view import CHROMIUM, CHROMIUM_ARGS

if TYPE_CHECKING:
    from playwright.sync_api import Page

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[2]
STEP_X = REPO / "tests" / "data" / "reference-step-x.mcap"
AXES = (("x", "um"), ("y", "um"), ("z", "um"), ("theta", "urad"), ("phi", "urad"),
        ("psi", "urad"))
SCALE = 1e6  # the page shows um and urad
ROUNDING = 0.0006  # the panel shows 3 decimals


@contextmanager
def browser_page() -> Iterator[Page]:
    """A page of headless Debian chromium; skips, naming what is missing, without one."""
    if not Path(CHROMIUM).is_file():
        pytest.skip(f"{CHROMIUM} not found: apt-get install chromium")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("the playwright package is not installed: pip install -e '.[test]'")
    import os

    args = [*CHROMIUM_ARGS, *(["--no-sandbox"] if os.geteuid() == 0 else [])]
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=args)
        try:
            yield browser.new_page(viewport={"width": 1000, "height": 700})
        finally:
            browser.close()


@contextmanager
def view(*args: str) -> Iterator[str]:
    """``positioner view ARGS --listen 127.0.0.1:0``; yields the page's URL; stops it."""
    p = subprocess.Popen([POSITIONER, "view", *args, "--listen", "127.0.0.1:0"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         stdin=subprocess.DEVNULL)
    try:
        sel = selectors.DefaultSelector()
        assert p.stdout is not None
        sel.register(p.stdout, selectors.EVENT_READ)
        line = p.stdout.readline() if sel.select(timeout=30) else ""
        assert line.startswith("positioner view: http://"), \
            f"no URL from positioner view: {line!r} {p.poll()}"
        yield line.split()[2]
    finally:
        p.send_signal(signal.SIGINT)
        try:
            _, err = p.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()
            raise
    assert p.returncode == 0, err


def shown(page: Page) -> dict[str, float | None]:
    """The panel's numbers, read as text in one go (the page redraws 20 times a second), as
    floats (None for '-'), with the stamp of the pose they show."""
    cells = [f"{a}-{col}" for a, _ in AXES for col in ("setpoint", "estimate", "truth", "error")]
    got = page.evaluate("(ids) => Object.fromEntries(ids.map((i) => [i, "
                        "document.getElementById(i).textContent]).concat([['stamp_ns', "
                        "document.getElementById('t').dataset.stampNs]]))", cells)
    return {k: None if v in ("-", "", None) else float(v) for k, v in got.items()}


def screenshots(page: Page) -> tuple[np.ndarray, np.ndarray]:
    """One screenshot (grey levels) of the page, and its part where the Rerun viewer is (one
    shot: under the software rasterizer each one costs seconds)."""
    from PIL import Image

    png = page.screenshot(timeout=60_000)
    grey = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=float)
    box = page.locator("#rerun").bounding_box()
    assert box is not None, "no Rerun viewer on the page"
    top, left = int(box["y"]), int(box["x"])
    return grey, grey[top:top + int(box["height"]), left:left + int(box["width"])]


def pixel_spread(grey: np.ndarray) -> float:
    return float(grey.std())


def wait_for_viewer(page: Page, timeout_s: float = 30.0) -> None:
    """Until Rerun's web app in the iframe has started (its page sets ``window._handle``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frame = next((f for f in page.frames if "/rerun/" in f.url), None)
        if frame is not None and frame.evaluate("() => !!window._handle"):
            return
        time.sleep(0.25)
    raise AssertionError(f"the Rerun viewer did not start within {timeout_s:g} s")


# The seek race, made certain: the next snapshot the page receives after ``__holdNext`` is
# set (pushed on the stream, or the answer to a poll) is handed to the page 1 s late, so it
# arrives after the answer to a seek made meanwhile; it holds the clock and numbers of before.
HOLD_NEXT = """
window.__holdNext = false; window.__held = 0;
const __hold = (deliver) => {
  if (!window.__holdNext) return deliver();
  window.__holdNext = false; window.__held += 1; setTimeout(deliver, 1000);
};
const __NativeSource = window.EventSource;
window.EventSource = class extends __NativeSource {
  get onmessage() { return super.onmessage; }
  set onmessage(h) { super.onmessage = (m) => __hold(() => h.call(this, m)); }
};
const __fetch = window.fetch.bind(window);
window.fetch = async (input, init) => {
  const r = await __fetch(input, init);
  if (String(input).includes("status.json") && window.__holdNext)
    await new Promise((done) => __hold(done));
  return r;
};
"""


def recorded(rec: Recording, suffix: str) -> dict[str, np.ndarray]:
    return rec.read(ch.key("sim0", suffix))


def test_the_page_shows_a_live_run_as_it_goes_and_agrees_with_the_bus(
        tmp_path: Path, no_leftovers: str) -> None:
    run, out = start_run(tmp_path, "viewed", duration=300)
    try:
        find_node(no_leftovers, "source")
        wait_for_data(out, run, 0.2)
        ep = next(a for a in run.args if str(a).startswith("tcp/"))  # type: ignore[union-attr]
        with view("--connect", str(ep), "--rerun") as url, browser_page() as page:
            page.goto(url)
            page.wait_for_function("() => window.viewStats.updates > 3 && "
                                   "window.viewStats.last.stamp_ns !== null", timeout=20_000)
            first = shown(page)
            page.wait_for_function(
                f"() => window.viewStats.last.stamp_ns > {first['stamp_ns']}", timeout=10_000)
            time.sleep(0.5)
            second = shown(page)
            nodes = page.inner_text("#nodes")
            ages = page.evaluate("() => window.viewStats.ages_ms")
            # the run ends (the launcher stops every node; the logger closes its file); the
            # page and the viewer stay, with what they were sent, and a software-rendered
            # viewer that no longer follows new data leaves the CPU to the screenshots
            run.send_signal(signal.SIGINT)
            run.communicate(timeout=30)
            wait_for_viewer(page)
            time.sleep(1.0)
            shot, canvas = screenshots(page)
    finally:
        if run.poll() is None:
            run.send_signal(signal.SIGINT)
            run.communicate(timeout=30)
    assert "source" in nodes and "controller" in nodes and "logger" in nodes
    assert second["stamp_ns"] > first["stamp_ns"]  # type: ignore[operator]
    changed = [k for k in first if k.endswith("-estimate") and first[k] != second[k]]
    assert changed, f"no estimate shown changed between two reads: {first} {second}"
    assert ages and all(a >= 0 for a in ages)  # the page measured how old each update was
    assert pixel_spread(shot) > 10 and pixel_spread(canvas) > 5, "a blank page or viewer"
    with Recording(out) as rec:  # the logger's copy of the bus
        truth = recorded(rec, ch.TRUTH.suffix)
        est = recorded(rec, ch.ESTIMATE.suffix)
        sp = recorded(rec, ch.SETPOINT.suffix)
    for snap in (first, second):
        i = np.flatnonzero(truth["stamp_ns"] == snap["stamp_ns"])
        assert i.size == 1, f"stamp {snap['stamp_ns']} shown is not one the bus carried"
        # the controller's estimates and the source's truth reach the view in batches of
        # their own: at lockstep's speed 200 ms of the run is ~30 ms of wall, less than the
        # two can be apart (a value 1 nm off every one in that window, a clean-clone run)
        near = np.abs(est["stamp_ns"] - truth["stamp_ns"][i[0]]) < 1_000_000_000
        for a, _ in AXES:
            assert abs(snap[f"{a}-truth"] - truth[a][i[0]] * SCALE) < ROUNDING  # type: ignore[operator]
            # the estimate shown is the newest the view had: one of the bus's near that stamp
            assert np.min(np.abs(est[a][near] * SCALE - snap[f"{a}-estimate"])) < ROUNDING
            assert np.min(np.abs(sp[a] * SCALE - snap[f"{a}-setpoint"])) < ROUNDING


def test_a_recording_plays_and_seeks_to_the_recorded_values(tmp_path: Path) -> None:
    with Recording(STEP_X) as rec:
        sp = recorded(rec, ch.SETPOINT.suffix)
        truth = recorded(rec, ch.TRUTH.suffix)
    t0 = int(min(sp["stamp_ns"][0], truth["stamp_ns"][0]))
    with view(str(STEP_X)) as url, browser_page() as page:
        page.add_init_script(HOLD_NEXT)
        page.goto(url)
        page.wait_for_function("() => window.viewStats.updates > 2", timeout=20_000)
        assert page.is_visible("#slider") and "recording" in page.inner_text("#mode")
        before = shown(page)["stamp_ns"]
        seen = []
        for t_s in (0.65, 0.25):  # a plateau 100 um up, then back at home (step-x)
            if t_s == 0.65:  # a snapshot of before the seek, held back, arrives after it
                page.evaluate("() => { window.viewStats.shown = []; window.__holdNext = true; }")
                page.wait_for_function("() => window.__held === 1", timeout=5_000)
            page.eval_on_selector("#slider", f"(e) => {{ e.value = {t_s}; "
                                  "e.dispatchEvent(new Event('change')); }")
            page.wait_for_function(f"() => document.getElementById('clock').textContent"
                                   f".startsWith('{t_s:.3f}')", timeout=5_000)
            now = shown(page)
            if t_s == 0.65:
                time.sleep(1.5)  # the held snapshot has come meanwhile
                stamps = page.evaluate("() => window.viewStats.shown.map((e) => e[1])")
                first = stamps.index(now["stamp_ns"])
                assert before != now["stamp_ns"] and \
                    all(st == now["stamp_ns"] for st in stamps[first:]), (
                        f"after the seek had shown {now['stamp_ns']} the page went back to "
                        f"{[st for st in stamps[first:] if st != now['stamp_ns']][:1]}")
                assert page.evaluate("() => window.viewStats.stale") >= 1  # dropped
            i = int(np.searchsorted(sp["stamp_ns"], t0 + round(t_s * 1e9), side="right")) - 1
            j = int(np.searchsorted(truth["stamp_ns"], t0 + round(t_s * 1e9), side="right")) - 1
            for a, _ in AXES:
                assert abs(now[f"{a}-setpoint"] - sp[a][i] * SCALE) < ROUNDING  # type: ignore[operator]
                assert abs(now[f"{a}-truth"] - truth[a][j] * SCALE) < ROUNDING  # type: ignore[operator]
            seen.append(now["x-setpoint"])
        assert seen[0] != seen[1]  # the seek moved the numbers, not only the clock
        page.click("#play")
        page.wait_for_function("() => window.viewStats.last.player.playing && "
                               "window.viewStats.last.player.t_s > 0.4", timeout=10_000)
        page.click("#play")  # pause
        page.wait_for_function("() => !window.viewStats.last.player.playing", timeout=5_000)
        wait_for_viewer(page)
        time.sleep(1.0)
        shot, canvas = screenshots(page)
        assert pixel_spread(shot) > 10 and pixel_spread(canvas) > 5, "a blank page or viewer"


@pytest.mark.no_kernels
def test_view_beyond_loopback_without_a_login_is_one_line(tmp_path: Path) -> None:
    res = run_cli(["view", str(STEP_X), "--listen", "0.0.0.0:0"])
    assert_one_line_error(res, "--listen 0.0.0.0:0", "--user", "--password-file")
    res = run_cli(["view", str(tmp_path / "none.mcap")])
    assert_one_line_error(res, "none.mcap", "no such file")
    res = run_cli(["view", str(STEP_X), "--listen", "nowhere"])
    assert_one_line_error(res, "--listen 'nowhere'", "HOST:PORT")
