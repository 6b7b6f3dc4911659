"""The view's server on a recording (issue 18, the seek race): a seek's answer and the
snapshots pushed to the page around it can arrive in either order; each carries a number in the
order it was made, so the page can show only the newest. Checked on a real recording (the
step-x reference), a real HTTP server on a free loopback port, and a real stream reader."""

from __future__ import annotations

import http.client
import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording
from positioner.view.player import RecordingView
from positioner.view.server import ViewServer

STEP_X = Path(__file__).resolve().parents[2] / "data" / "reference-step-x.mcap"
AXES = (("x", "um"), ("y", "um"), ("z", "um"))
ROUNDING = 0.0006  # the snapshot rounds to 3 decimals of um


@pytest.fixture(scope="module")
def served() -> Iterator[tuple[ViewServer, RecordingView]]:
    rec = RecordingView(STEP_X)
    server = ViewServer(rec, "127.0.0.1", 0).start()
    try:
        yield server, rec
    finally:
        server.close()
        rec.close()


def _post(port: int, path: str) -> dict[str, Any]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request("POST", path)
        resp = conn.getresponse()
        assert resp.status == 200, resp.read()
        return dict(json.loads(resp.read()))
    finally:
        conn.close()


def _read_stream(port: int, out: list[dict[str, Any]], stop: threading.Event) -> None:
    """The page's side of ``/stream``: every pushed snapshot, in the order it came."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request("GET", "/stream")
        resp = conn.getresponse()
        assert resp.status == 200 and resp.getheader("Content-Type") == "text/event-stream"
        while not stop.is_set():
            line = resp.readline()
            if not line:
                return
            if line.startswith(b"data: "):
                out.append(json.loads(line[len(b"data: "):]))
    finally:
        conn.close()


def test_every_snapshot_is_numbered_in_the_order_made_and_one_clock_with_its_values(
        served: tuple[ViewServer, RecordingView]) -> None:
    """Seeks to and fro while the stream pushes at 20 Hz: ordered by their numbers, the
    snapshots after a seek's answer all show the seek's time (the recording is paused), none
    shows an earlier one, and each shows the recorded setpoint at its own clock's time."""
    server, rec = served
    with Recording(STEP_X) as r:
        sp = r.read(ch.key("sim0", ch.SETPOINT.suffix))
    pushed: list[dict[str, Any]] = []
    stop = threading.Event()
    reader = threading.Thread(target=_read_stream, args=(server.port, pushed, stop),
                              daemon=True)
    reader.start()
    answers = []
    try:
        for t_s in (0.65, 0.25, 0.65, 0.25, 0.4, 0.65):  # step-x: home, 100 um up, ...
            answers.append((t_s, _post(server.port, f"/seek?t={t_s}")))
            got = len(pushed)
            while len(pushed) < got + 2 and reader.is_alive():  # two pushes after it
                stop.wait(0.01)
    finally:
        stop.set()
        reader.join(5)
    seqs = [s["view"]["seq"] for s in pushed]
    assert len(seqs) > 10 and seqs == sorted(seqs) and len(set(seqs)) == len(seqs), \
        "the stream's snapshots are not numbered in the order pushed"
    boots = {s["view"]["boot_ns"] for s in pushed + [a for _, a in answers]}
    assert boots == {server.boot_ns}
    every = sorted(pushed + [a for _, a in answers], key=lambda s: int(s["view"]["seq"]))
    for snap in every:  # one clock read: the values are the recording's at the time shown
        t_ns = rec.start_ns + round(snap["player"]["t_s"] * 1e9)
        i = int(np.searchsorted(sp["stamp_ns"], t_ns, side="right")) - 1
        for a, u in AXES:
            assert abs(snap["setpoint"][f"{a}_{u}"] - sp[a][i] * 1e6) < ROUNDING, (
                f"snapshot {snap['view']['seq']} shows the clock at "
                f"{snap['player']['t_s']:.3f} s with another time's setpoint")
    for k, (t_s, ans) in enumerate(answers):
        assert ans["player"]["t_s"] == pytest.approx(t_s, abs=1e-9)
        upto = answers[k + 1][1]["view"]["seq"] if k + 1 < len(answers) else None
        after = [s for s in every if s["view"]["seq"] > ans["view"]["seq"]
                 and (upto is None or s["view"]["seq"] < upto)]
        assert after, f"no snapshot pushed after the seek to {t_s}"
        stale = [s["player"]["t_s"] for s in after if s["player"]["t_s"] != ans["player"]["t_s"]]
        assert not stale, (f"numbered after the seek to {t_s} s, snapshots show the clock "
                           f"at {stale[:3]} s")
    # the two plateaus differ: the seeks moved the numbers, not only the clock
    assert answers[0][1]["setpoint"]["x_um"] != answers[1][1]["setpoint"]["x_um"]


def test_a_bad_rate_is_refused_with_what_was_wrong(
        served: tuple[ViewServer, RecordingView]) -> None:
    with pytest.raises(ValueError, match="rate 0 Hz"):
        ViewServer(served[1], "127.0.0.1", 0, rate_hz=0)


def test_the_stream_asks_for_the_login_as_every_route_does(
        served: tuple[ViewServer, RecordingView]) -> None:
    import base64

    server = ViewServer(served[1], "127.0.0.1", 0, login=("watcher", "s3cret")).start()
    try:
        for auth, code in ((None, 401), ("watcher:wrong", 401), ("watcher:s3cret", 200)):
            conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
            headers = {} if auth is None else {
                "Authorization": "Basic " + base64.b64encode(auth.encode()).decode()}
            conn.request("GET", "/stream", headers=headers)
            resp = conn.getresponse()
            assert resp.status == code, auth
            if code == 200:
                first = resp.readline()
                assert first.startswith(b"data: ") and json.loads(first[6:])["view"]["seq"] >= 1
            conn.close()
    finally:
        server.close()
