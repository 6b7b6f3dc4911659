"""Bad input, generated (issue 11, part 3): mutated recordings through the reader, the report
and recover; experiment files and calibration records with any key given any value.

DESIGN.md section 8: "Bad input gets a clear one-line error and changes nothing". Each case
ends in a one-line ValueError, or in a result with the bad part counted and skipped -- never
another exception, a hang, or a half-written output.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from positioner.analysis.paper import report
from positioner.calibration.record import datasheet_record, from_dict
from positioner.datasets.reader import Recording
from positioner.datasets.recover import recover
from positioner.run.experiments import ExperimentError, load_experiment
from positioner.stage.params import NOMINAL

DATA = Path(__file__).parents[1] / "data"
SMALL = DATA / "golden-small.mcap"  # 12 kB: two chunks, five channels, events, calibration
ORIGINAL = SMALL.read_bytes()
# FUZZ_EXAMPLES=600 for a longer search (600 per test found nothing more on 2026-12-17)
SETTINGS = settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "60")), deadline=None,
                    derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


def one_line(e: BaseException) -> str:
    text = str(e)
    assert text and "\n" not in text, repr(text)
    return text


# -- recordings -------------------------------------------------------------------------------
Mutation = tuple[str, int, int, bytes]
mutations = st.lists(st.tuples(st.sampled_from(["flip", "bytes", "cut", "zero", "truncate"]),
                               st.integers(0, 2**31), st.integers(1, 512),
                               st.binary(min_size=1, max_size=16)), min_size=1, max_size=4)


def mutate(original: bytes, edits: list[Mutation]) -> bytes:
    """The file with a few bytes overwritten or flipped, a stretch cut out or zeroed, or cut
    short (the edits are drawn, not the bytes, so a failing case prints short)."""
    data = bytearray(original)
    for kind, where, n, new in edits:
        if not data:
            break
        at = where % len(data)
        if kind == "flip":
            data[at] ^= 1 << (n % 8)
        elif kind == "bytes":
            data[at:at + len(new)] = new
        elif kind == "cut":
            del data[at:at + n]
        elif kind == "zero":
            data[at:at + n] = bytes(min(n, len(data) - at))
        else:
            del data[at:]
    return bytes(data)


def _read_everything(path: Path) -> None:
    with Recording(path) as rec:
        for topic, message in rec.topics().items():
            if message.startswith("json:"):
                rec.json(topic)
            else:
                cols = rec.read(topic)
                assert len({v.shape[0] for v in cols.values()}) <= 1
        rec.counts()


@SETTINGS
@given(edits=mutations)
def test_a_mutated_recording_reads_reports_and_recovers_or_is_one_line(
        edits: list[Mutation], tmp_path_factory: pytest.TempPathFactory) -> None:
    tmp = tmp_path_factory.mktemp("fuzz")
    src = tmp / "bad.mcap"
    src.write_bytes(mutate(ORIGINAL, edits))
    for step in (_read_everything, report):
        try:
            step(src)
        except ValueError as e:
            one_line(e)
    out = tmp / "out.mcap"
    try:
        summary = recover(src, out)
    except ValueError as e:
        one_line(e)
        assert not out.exists() and not list(tmp.glob(".*")), "a half-written output"
    else:
        # what recover writes is complete: the stock reader takes all of it
        from mcap.reader import make_reader

        with open(out, "rb") as f:
            n = sum(1 for _ in make_reader(f).iter_messages())
        assert n == summary["messages"]
    shutil.rmtree(tmp)


# -- experiment files -------------------------------------------------------------------------
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) \
            else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def to_toml(doc: dict[str, Any]) -> str:
    """A TOML text of a document of scalars, arrays, tables and arrays of tables."""
    lines = [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in doc.items()
             if not isinstance(v, dict) and not (isinstance(v, list) and v
                                                 and all(isinstance(x, dict) for x in v))]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{json.dumps(k)}]")
            lines += [f"{json.dumps(a)} = {_toml_value(b)}" for a, b in v.items()]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for t in v:
                lines.append(f"[[{json.dumps(k)}]]")
                lines += [f"{json.dumps(a)} = {_toml_value(b)}" for a, b in t.items()]
    return "\n".join(lines) + "\n"


BASE_EXPERIMENT: dict[str, Any] = {
    "name": "fuzz", "description": "d", "paper_ref": "", "figures": ["step"],
    "duration_s": 1.0, "start": {"x_mm": 1.0},
    "x": [{"kind": "staircase", "at_s": 0.1, "size_um": 10.0, "count": 2, "dwell_s": 0.2,
           "back_down": True, "repeat": 2, "period_s": 0.5}],
    "y": [{"kind": "trapezoid", "at_s": 0.2, "distance_mm": 5.0, "speed_m_s": 0.1,
           "accel_m_s2": 1.0}],
}
scalars = st.one_of(st.booleans(), st.integers(-10**6, 10**6),
                    st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=8), st.lists(st.integers(-3, 3), max_size=3))


@st.composite
def experiment_docs(draw: st.DrawFn) -> dict[str, Any]:
    doc = json.loads(json.dumps(BASE_EXPERIMENT))
    for _ in range(draw(st.integers(1, 3))):
        where = draw(st.sampled_from(["top", "start", "x", "y"]))
        table = doc if where == "top" else doc[where] if where == "start" else doc[where][0]
        keys = sorted(k for k, v in table.items() if not isinstance(v, dict | list)
                      or where != "top")
        action = draw(st.sampled_from(["set", "drop", "add"]))
        if action == "add" or not keys:
            table[draw(st.sampled_from(["colour", "x_in", "speed", "repeat", "period_s",
                                        "count", "y_mm"]))] = draw(scalars)
        elif action == "drop":
            table.pop(draw(st.sampled_from(keys)), None)
        else:
            table[draw(st.sampled_from(keys))] = draw(scalars)
    return doc


@SETTINGS
@given(doc=experiment_docs())
def test_an_experiment_file_loads_or_is_refused_in_one_line_naming_it(
        doc: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> None:
    path = tmp_path_factory.mktemp("exp") / "fuzz.toml"
    path.write_text(to_toml(doc))
    try:
        exp = load_experiment(path)
    except ExperimentError as e:
        assert one_line(e).startswith(str(path))
    else:  # what loads is runnable: a finite reference over its duration
        t = np.linspace(0.0, exp.duration_s, 200)
        for part in exp.trajectory().sample(t):
            assert np.isfinite(part).all()


def test_the_base_experiment_of_the_fuzz_loads(tmp_path: Path) -> None:
    # the mutations start from a valid document: a refusal is the mutation's doing
    path = tmp_path / "fuzz.toml"
    path.write_text(to_toml(BASE_EXPERIMENT))
    exp = load_experiment(path)
    assert len(exp.profiles["x"]) == 2 and exp.name == "fuzz"


# -- calibration records ----------------------------------------------------------------------
def _record_doc() -> dict[str, Any]:
    return json.loads(json.dumps(datasheet_record("sim0", NOMINAL).to_dict()))


@st.composite
def record_docs(draw: st.DrawFn) -> dict[str, Any]:
    doc = _record_doc()
    for _ in range(draw(st.integers(1, 3))):
        table = doc
        path = []
        while True:  # walk down to a table, then change one of its entries
            keys = sorted(table)
            if not keys:
                break
            k = draw(st.sampled_from(keys))
            if isinstance(table[k], dict) and draw(st.booleans()):
                table, path = table[k], [*path, k]
                continue
            action = draw(st.sampled_from(["set", "drop", "element"]))
            if action == "drop":
                del table[k]
            elif action == "element" and isinstance(table[k], list) and table[k]:
                i = draw(st.integers(0, len(table[k]) - 1))
                table[k][i] = draw(scalars)
            else:
                table[k] = draw(scalars)
            break
    return doc


@SETTINGS
@given(doc=record_docs())
def test_a_calibration_record_is_read_or_refused_in_one_line(doc: dict[str, Any]) -> None:
    try:
        rec = from_dict(doc, "sim0", where="rec.toml")
    except ValueError as e:
        assert one_line(e).startswith("rec.toml")
    else:  # what is accepted is finite: the decoder will not divide by a NaN later
        for params in rec.models.values():
            for v in params.__dict__.values():
                if isinstance(v, float):
                    assert math.isfinite(v)


def test_the_datasheet_record_round_trips_through_its_document() -> None:
    rec = from_dict(_record_doc(), "sim0")
    assert rec.name == "datasheet"


# -- command-line arguments -------------------------------------------------------------------
# a bad value of each option of `positioner run` (the options are a public contract)
BAD_RUN_OPTIONS: dict[str, list[str]] = {
    "--seed": ["-1", "x", "1e3", "99999999999999999999999"],
    "--stage-seed": ["-2", "nan", ""],
    "--decoder": ["kalman", "", "PAPER"],
    "--duration": ["0", "-1", "nan", "inf", "1e9", "abc"],
    "--rig": ["a b", "sim0/x", "", "x" * 65],
    "--truth": ["yes", "1", ""],
    "--mode": ["fast", "", "realtime-ish"],
    "--watchdog-ms": ["0", "-5", "nan", "1e12", "ms"],
    "--tilt-gain": ["0", "3", "nan", "-1"],
    "--listen": ["127.0.0.1", "udp/", "tcp/"],
    "--calibration": ["/nonexistent/cal.toml"],
    "--out": ["/nonexistent-dir/x.mcap", "run.txt"],
}
GOOD_RUN_OPTIONS: dict[str, str] = {"--seed": "3", "--decoder": "paper", "--duration": "0.5",
                                    "--truth": "off", "--watchdog-ms": "25"}


@SETTINGS
@given(bad=st.lists(st.sampled_from(sorted(BAD_RUN_OPTIONS)), min_size=1, max_size=3,
                    unique=True),
       good=st.lists(st.sampled_from(sorted(GOOD_RUN_OPTIONS)), max_size=3, unique=True),
       pick=st.integers(0, 10**6), in_process=st.booleans())
def test_a_run_with_a_bad_option_is_refused_in_one_line_before_anything_starts(
        bad: list[str], good: list[str], pick: int, in_process: bool,
        tmp_path_factory: pytest.TempPathFactory) -> None:
    """DESIGN.md section 8: a bad option is one line (exit 2) and changes nothing: no
    recording, no runs/ or calibrations/ directory, no process."""
    from typer.testing import CliRunner

    from positioner.cli.main import app

    args = ["run", "hold"] + (["--in-process"] if in_process else [])
    for opt in good:
        if opt not in bad:
            args += [opt, GOOD_RUN_OPTIONS[opt]]
    for opt in bad:
        values = BAD_RUN_OPTIONS[opt]
        args += [opt, values[pick % len(values)]]
    cwd = tmp_path_factory.mktemp("cli")
    old = os.getcwd()
    os.chdir(cwd)
    try:
        res = CliRunner().invoke(app, args)
    finally:
        os.chdir(old)
    assert res.exit_code == 2, (args, res.exit_code, res.output)
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1, (args, res.output)
    assert list(cwd.iterdir()) == [], (args, list(cwd.iterdir()))


# -- sensor payloads into the controller ------------------------------------------------------
@pytest.fixture(scope="module")
def controller_logic() -> Any:
    from positioner.calibration.record import datasheet_record
    from positioner.control.settings import ControllerConfig
    from positioner.control.trajectory import Trajectory
    from positioner.nodes.controller_logic import ControllerLogic

    cal = datasheet_record("sim0", NOMINAL).params("quadrature")
    traj = Trajectory(start=np.zeros(6), profiles={})
    return ControllerLogic(NOMINAL, cal, traj, ControllerConfig(), np.zeros(6))


volts = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=200, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["values", "short", "long", "junk"]),
       v=st.lists(volts, min_size=6, max_size=6), d=st.lists(volts, min_size=3, max_size=3),
       junk=st.binary(max_size=200), seq=st.integers(0, 2**40))
def test_any_sensor_payload_gives_a_command_or_a_fault_that_says_why(
        controller_logic: Any, kind: str, v: list[float], d: list[float], junk: bytes,
        seq: int) -> None:
    """DESIGN.md section 8: "NaN or out-of-range sensor values" -- and payloads of the wrong
    length or no layout at all: the controller answers a sample with its command, or with a
    fault event naming the reason; it never raises."""
    from positioner.datasets import channels as ch
    from positioner.datasets.codec import codec, decode_json

    hall, laser = codec("HallSample").pack(seq, seq, v), codec("LaserSample").pack(seq, seq, d)
    if kind == "short":
        hall = hall[:-3]
    elif kind == "long":
        hall = hall + b"\x00" * 9
    elif kind == "junk":
        hall = junk
    out = controller_logic.on_sensor(ch.key("sim0", ch.LASER), laser)
    out += controller_logic.on_sensor(ch.key("sim0", ch.HALL), hall)
    finite = all(math.isfinite(x) for x in v + d)
    for c, payload in out:
        if c == ch.EVENTS:
            e = decode_json(payload)
            assert e["type"] == "fault" and e["detail"]["reason"], e
        else:  # a command: only for a whole, finite sample
            assert kind == "values" and finite, (kind, v, d)
            assert c in (ch.CURRENTS, ch.ESTIMATE, ch.SETPOINT, ch.WRENCH)
    if kind != "values" or not finite:
        assert not any(c == ch.CURRENTS for c, _ in out), "a command from a bad sample"
