"""What `positioner run` prints after a run: the loop line and the faults of the recording."""

from __future__ import annotations

import re
from pathlib import Path

from typer.testing import CliRunner

from positioner.cli.main import app
from positioner.cli.run import _alarms, _loop_line
from positioner.datasets import channels as ch
from positioner.datasets import events
from positioner.nodes.logger_logic import LoggerLogic


def test_loop_line_says_when_no_command_arrived_in_time() -> None:
    line = _loop_line({"samples": 2000, "misses": 2000, "late_applied": 185,
                       "latency_p50_ns": 0, "latency_p99_ns": 0})
    assert "no command arrived before its deadline" in line
    assert "185 commands applied late" in line
    assert "p50 0 us" not in line  # no latency figure made of zero samples


def test_loop_line_gives_the_latency_of_commands_in_time() -> None:
    line = _loop_line({"samples": 1000, "misses": 3, "latency_p50_ns": 200_000,
                       "latency_p99_ns": 450_000, "latency_p999_ns": 600_000,
                       "latency_max_ns": 900_000})
    assert "1000 samples, 3 deadline misses;" in line
    assert "p50 200 us" in line and "p99 450 us" in line and "max 900 us" in line


def test_alarms_lists_faults_and_safe_states_of_the_recording(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    log = LoggerLogic(path, 0, {})
    key = ch.key("sim0", ch.EVENTS)
    log.on_message(key, events.event(1_000_000, "source", events.Kind.EXPERIMENT_START, {}))
    log.on_message(key, events.event(269_000_000, "controller", events.Kind.FAULT,
                                     {"reason": "estimate out of range"}))
    log.on_message(key, events.event(292_000_000, "source", events.Kind.SAFE_STATE,
                                     {"reason": "no command"}))
    log.close()
    assert _alarms(path) == [
        "fault from controller at 0.269 s: estimate out of range",
        "safe_state from source at 0.292 s: no command",
    ]
    assert _alarms(tmp_path / "missing.mcap") == []


def test_a_flag_of_two_commands_is_declared_once_in_cli_options() -> None:
    """Issue 15: "--connect/--rig/--user declared in five CLI files: once" -- every flag is
    declared in one module of positioner/cli (options.py for those several commands take)."""
    cli = Path(__file__).parents[3] / "positioner" / "cli"
    where: dict[str, set[str]] = {}
    for path in cli.glob("*.py"):
        for flag in re.findall(r'(?:typer\.Option|_option)\(\s*"(--[a-z0-9-]+)"',
                               path.read_text()):
            where.setdefault(flag, set()).add(path.name)
    assert {"--connect", "--rig", "--user", "--tls-ca"} <= set(where)
    assert {f: m for f, m in where.items() if len(m) > 1} == {}
    assert where["--connect"] == where["--rig"] == {"options.py"}


def test_a_node_given_its_config_names_the_options_to_drop(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["node", "source", "--config", str(tmp_path / "run.toml"),
                                   "--seed", "0", "--calibrate-first", "--rig", "a"])
    assert res.exit_code == 2
    assert res.output.strip().splitlines() == [
        (f"positioner: error: --config {tmp_path / 'run.toml'} holds every setting of the run: "
         "drop --rig, --seed, --calibrate-first")]
