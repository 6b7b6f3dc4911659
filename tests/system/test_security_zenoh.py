"""A router that keeps strangers out and monitors read-only, and the monitor that watches through
it (issue 9; DESIGN.md section 8): real processes over Zenoh, on loopback and across two network
namespaces joined by a veth pair."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import POSITIONER, assert_one_line_error, run_cli

from positioner.bus.protocol import BusError
from positioner.bus.zenoh_config import free_port
from positioner.bus.zenoh_session import ZenohBus
from positioner.datasets import channels as ch
from positioner.datasets.reader import Recording

pytestmark = pytest.mark.slow

MARK = b"MONITOR-WAS-HERE"


def write_config(tmp: Path, listen: str) -> Path:
    for name, pw in (("rig", "rig-secret"), ("alice", "alice-secret"), ("olga", "olga-secret"),
                     ("wrong", "not-the-password")):
        (tmp / f"{name}.pw").write_text(pw + "\n")
    cfg = tmp / "router.toml"
    cfg.write_text(f'''listen = ["{listen}"]
rig = "sim0"

[[users]]
name = "rig"
role = "node"
password_file = "rig.pw"

[[users]]
name = "alice"
role = "monitor"
password_file = "alice.pw"

[[users]]
name = "olga"
role = "operator"
password_file = "olga.pw"
''')
    return cfg


def login(tmp: Path, user: str, endpoint: str) -> ZenohBus:
    return ZenohBus("sim0", connect=[endpoint], config_overrides={
        "transport/auth/usrpwd/user": user,
        "transport/auth/usrpwd/password": (tmp / f"{user}.pw").read_text().strip()})


def monitor_cmd(endpoint: str, *auth: str, netns: str | None = None, wait: float = 8
                ) -> list[str]:
    """``monitor --once --json``, waiting up to ``wait`` s for a pose (none comes where no
    run is going: then it answers after ``wait`` with the nodes it saw)."""
    cmd = [POSITIONER, "monitor", "--connect", endpoint, *auth, "--once", "--json",
           "--wait", f"{wait:g}"]
    return ["ip", "netns", "exec", netns, *cmd] if netns is not None else cmd


def monitor_once(endpoint: str, *auth: str, netns: str | None = None,
                 timeout: float = 40, wait: float = 8) -> subprocess.CompletedProcess[str]:
    return subprocess.run(monitor_cmd(endpoint, *auth, netns=netns, wait=wait),
                          capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL, check=False)


def monitor_beside(endpoint: str, *auth: str, netns: str | None = None
                   ) -> subprocess.Popen[str]:
    """``monitor_once`` started in the background: a check that needs the router, not the
    run, goes on beside the run's start-up; ``monitor_result`` collects it."""
    return subprocess.Popen(monitor_cmd(endpoint, *auth, netns=netns), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)


def monitor_result(p: subprocess.Popen[str], timeout: float = 40
                   ) -> subprocess.CompletedProcess[str]:
    try:
        out, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def wait_for_pose(endpoint: str, auth: list[str], netns: str | None = None,
                  within: float = 60) -> dict:
    """Poll ``monitor --once --json`` until the run's poses show (its nodes may be compiling)."""
    deadline = time.monotonic() + within
    last = None
    while time.monotonic() < deadline:
        last = monitor_once(endpoint, *auth, netns=netns)
        if last.returncode == 0:
            snap = json.loads(last.stdout)
            if snap["pose"] is not None:
                return snap
        time.sleep(1)
    raise AssertionError(f"the monitor saw no pose within {within:g} s: {last}")


def test_monitor_role_reads_but_cannot_move_the_stage(tmp_path: Path) -> None:
    """A router with users: the run's nodes log in as ``node``; a ``monitor`` sees live poses,
    and its puts on command/**, setpoint/** and calibration reach no node -- the logger, which
    subscribes to everything a node may receive, never records them, and the controller never
    acknowledges the record; an ``operator``'s setpoint does reach the nodes, its command does
    not. Wrong credentials, and none at all, are refused."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = write_config(tmp_path, ep)
    router = subprocess.Popen([POSITIONER, "router", "--config", str(cfg)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              stdin=subprocess.DEVNULL)
    run = None
    strangers: list[subprocess.Popen[str]] = []
    try:
        assert router.stdout is not None
        line = router.stdout.readline()
        assert "listening on" in line and "alice (monitor)" in line, line
        # strangers: a wrong password, and no credentials at all (the router refuses them:
        # beside the run's start-up)
        strangers = [monitor_beside(ep, "--user", "alice", "--password-file",
                                    str(tmp_path / "wrong.pw")), monitor_beside(ep)]
        out = tmp_path / "run.mcap"
        run = subprocess.Popen([POSITIONER, "run", "hold", "--duration", "12", "--connect", ep,
                                "--router-config", str(cfg), "--out", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               stdin=subprocess.DEVNULL, cwd=tmp_path)
        snap = wait_for_pose(ep, ["--user", "alice", "--password-file", str(tmp_path / "alice.pw")])
        assert {"source", "controller", "logger"} <= set(snap["nodes"])
        assert snap["experiment"]["name"] == "hold"

        bogus_record = json.dumps({"name": "MONITOR-RECORD", "rig": "sim0"}).encode()
        with login(tmp_path, "alice", ep) as mon, login(tmp_path, "olga", ep) as op:
            for _ in range(20):
                mon.put(ch.CURRENTS, MARK)
                mon.put(ch.SETPOINT, MARK)
                mon.put(ch.CALIBRATION, bogus_record)
                mon.put(ch.EVENTS, MARK)
                op.put(ch.CURRENTS, MARK)
                op.put(ch.SETPOINT, b"OPERATOR-SETPOINT")
                time.sleep(0.01)
        wrong, anon = (monitor_result(p) for p in strangers)
        assert wrong.returncode == 2 and "refused these credentials" in wrong.stderr, wrong.stderr
        assert anon.returncode == 2 and "without credentials" in anon.stderr, anon.stderr
        _, err = run.communicate(timeout=120)
        assert run.returncode == 0, err
    finally:
        for p in (*strangers, run, router):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(15)
    with Recording(out) as rec:
        payloads = [(t, d) for t, _, d in rec.messages()]
        evs = rec.json("positioner/sim0/events")
    assert not [t for t, d in payloads if MARK in d], "a monitor's put reached a node"
    assert not [e for e in evs if "MONITOR-RECORD" in json.dumps(e)]
    # the operator's setpoint got through (the role may put there), its command did not
    assert [t for t, d in payloads if d == b"OPERATOR-SETPOINT"]
    assert sum(1 for t, _ in payloads if t.endswith("command/currents")) >= 12_000


# --------------------------------------------------------------------------- two hosts


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=False)


@pytest.fixture
def two_hosts() -> Iterator[tuple[str, str, str]]:
    """Two network namespaces joined by a veth pair: (rig ns, laptop ns, rig address)."""
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2) on this machine")
    tag = uuid.uuid4().hex[:6]
    a, b = f"pos-rig-{tag}", f"pos-lap-{tag}"
    probe = _ip("netns", "add", a)
    if probe.returncode != 0:
        pytest.skip(f"`ip netns add` is not permitted here: {probe.stderr.strip()}")
    net = 100 + int(tag, 16) % 150
    rig_ip, lap_ip = f"10.213.{net}.1", f"10.213.{net}.2"
    try:
        steps = [("netns", "add", b),
                 ("link", "add", f"v{tag}a", "type", "veth", "peer", "name", f"v{tag}b"),
                 ("link", "set", f"v{tag}a", "netns", a),
                 ("link", "set", f"v{tag}b", "netns", b),
                 ("-n", a, "addr", "add", f"{rig_ip}/24", "dev", f"v{tag}a"),
                 ("-n", b, "addr", "add", f"{lap_ip}/24", "dev", f"v{tag}b"),
                 ("-n", a, "link", "set", f"v{tag}a", "up"),
                 ("-n", b, "link", "set", f"v{tag}b", "up"),
                 ("-n", a, "link", "set", "lo", "up"),
                 ("-n", b, "link", "set", "lo", "up")]
        for step in steps:
            r = _ip(*step)
            if r.returncode != 0:
                pytest.skip(f"`ip {' '.join(step)}` is not permitted here: {r.stderr.strip()}")
        yield a, b, rig_ip
    finally:
        _ip("netns", "del", a)
        _ip("netns", "del", b)  # deleting a namespace removes its end of the veth pair


def test_a_monitor_on_another_host_sees_the_run_and_strangers_are_kept_out(
        tmp_path: Path, two_hosts: tuple[str, str, str]) -> None:
    """The pipeline (the launcher's router with credentials, listening on the veth address, and
    every node) runs in one namespace; ``positioner monitor --once --json`` runs in the other
    and sees live poses across the link. From there a wrong password is refused, a client
    without credentials cannot connect, and a monitor-role client cannot move the stage."""
    rig_ns, lap_ns, rig_ip = two_hosts
    ep = f"tcp/{rig_ip}:{7447 + os.getpid() % 1000}"
    cfg = write_config(tmp_path, ep)
    out = tmp_path / "run.mcap"
    # long enough never to end by itself, stopped (Ctrl-C) once the laptop has seen it: a
    # 15 s hold, batched, was over in a few seconds, before the laptop's second monitor had
    # started ("Unable to connect ... Timeout": the router had gone with the run)
    run = subprocess.Popen(["ip", "netns", "exec", rig_ns, POSITIONER, "run", "hold",
                            "--duration", "300", "--listen", ep, "--router-config", str(cfg),
                            "--out", str(out)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           stdin=subprocess.DEVNULL, cwd=tmp_path)
    try:
        alice = ["--user", "alice", "--password-file", str(tmp_path / "alice.pw")]
        snap = wait_for_pose(ep, alice, netns=lap_ns, within=90)
        assert {"source", "controller", "logger"} <= set(snap["nodes"])
        assert snap["loop"] is not None and snap["loop"]["samples"] > 0
        first = snap["stamp_ns"]
        # strangers from the laptop: a wrong password, no credentials (beside what follows)
        strangers = [monitor_beside(ep, "--user", "alice", "--password-file",
                                    str(tmp_path / "wrong.pw"), netns=lap_ns),
                     monitor_beside(ep, netns=lap_ns)]
        time.sleep(1.0)
        later = wait_for_pose(ep, alice, netns=lap_ns)
        assert later["stamp_ns"] > first  # live: the poses move on across the link

        wrong, anon = (monitor_result(p) for p in strangers)
        assert wrong.returncode == 2 and "refused" in wrong.stderr, wrong.stderr
        assert anon.returncode == 2 and "without credentials" in anon.stderr, anon.stderr

        # a monitor-role client in the laptop namespace puts where only nodes may
        script = (
            "import sys, time\n"
            "from positioner.bus.zenoh_session import ZenohBus\n"
            "from positioner.datasets import channels as ch\n"
            f"b = ZenohBus('sim0', connect=['{ep}'], config_overrides={{"
            "'transport/auth/usrpwd/user': 'alice', "
            f"'transport/auth/usrpwd/password': '{(tmp_path / 'alice.pw').read_text().strip()}'}})\n"
            "for _ in range(50):\n"
            f"    b.put(ch.CURRENTS, {MARK!r}); b.put(ch.SETPOINT, {MARK!r}); time.sleep(0.01)\n"
            "b.close()\n")
        import sys
        put = subprocess.run(["ip", "netns", "exec", lap_ns, sys.executable, "-c", script],
                             capture_output=True, text=True, timeout=60, check=False)
        assert put.returncode == 0, put.stderr
        assert run.poll() is None, "the run ended before the checks did"
        run.send_signal(signal.SIGINT)
        _, err = run.communicate(timeout=60)
        assert [ln for ln in err.splitlines() if ln.strip()][-1].startswith(
            "positioner: error: interrupted"), err
    finally:
        if run.poll() is None:
            run.terminate()
            run.wait(20)
    with Recording(out) as rec:
        assert not rec.truncated  # the logger, stopped last, closed the file
        assert not [t for t, _, d in rec.messages() if MARK in d]
        counts = rec.counts()
        # every sample answered, none commanded by the laptop
        assert counts["positioner/sim0/command/currents"] == counts["positioner/sim0/sensors/hall"]
        assert counts["positioner/sim0/sensors/hall"] > 1000


def test_launcher_refuses_an_open_listener_in_one_line(tmp_path: Path) -> None:
    res = run_cli(["run", "hold", "--duration", "0.5", "--listen",
                   f"tcp/0.0.0.0:{free_port()}", "--out", str(tmp_path / "x.mcap")], timeout=60)
    assert_one_line_error(res, "beyond loopback")
    assert not list(tmp_path.iterdir())


@pytest.mark.no_kernels
def test_a_bad_router_config_is_one_line(tmp_path: Path) -> None:
    cfg = tmp_path / "r.toml"
    cfg.write_text('[[users]]\nname = "bob"\nrole = "admin"\npassword_file = "x"\n')
    assert_one_line_error(run_cli(["router", "--config", str(cfg)]), "role 'admin'")


@pytest.mark.no_kernels
def test_bus_error_names_refused_credentials(tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = write_config(tmp_path, ep)
    from positioner.bus.router import start_router
    from positioner.bus.security import RouterConfig
    with start_router(config=RouterConfig.load(cfg)):
        with pytest.raises(BusError, match="refused these credentials"):
            login(tmp_path, "wrong", ep).close()
        with login(tmp_path, "rig", ep) as ok:
            assert ok.alive_nodes(0.2) == set()


@pytest.fixture
def certificates(tmp_path: Path) -> Path:
    """A CA, the router's certificate (localhost) and a laptop's client certificate."""
    if shutil.which("openssl") is None:
        pytest.skip("no openssl to make test certificates")
    d = tmp_path / "pki"
    d.mkdir()

    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, capture_output=True, check=True)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=positioner-test-ca")
    (d / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name in ("router", "laptop"):
        ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
            f"{name}.csr", "-subj", f"/CN={name}")
        ssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext")
    return d


@pytest.mark.no_kernels
def test_tls_listener_with_client_certificates(tmp_path: Path, certificates: Path) -> None:
    """TLS with client certificates (mTLS) on the laptops' listener, user/password roles on
    every link: a monitor with the CA, its certificate and its password sees the run over TLS;
    without a client certificate the router does not let it in."""
    pki = certificates
    tcp, tls = f"tcp/127.0.0.1:{free_port()}", f"tls/localhost:{free_port()}"
    cfg = write_config(tmp_path, tcp)
    cfg.write_text(cfg.read_text().replace(f'listen = ["{tcp}"]',
                                           f'listen = ["{tcp}", "{tls}"]')
                   + f'\n[tls]\nroot_ca_certificate = "{pki}/ca.pem"\n'
                     f'listen_certificate = "{pki}/router.pem"\n'
                     f'listen_private_key = "{pki}/router.key"\nclient_auth = true\n')
    router = subprocess.Popen([POSITIONER, "router", "--config", str(cfg)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              stdin=subprocess.DEVNULL)
    try:
        assert router.stdout is not None
        assert "listening on" in router.stdout.readline()
        tok = subprocess.Popen([POSITIONER, "node", "logger", "--connect", tcp, "--out",
                                str(tmp_path / "l.mcap"), "--user", "rig", "--password-file",
                                str(tmp_path / "rig.pw")], stdin=subprocess.DEVNULL,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        alice = ["--user", "alice", "--password-file", str(tmp_path / "alice.pw"),
                 "--tls-ca", str(pki / "ca.pem")]
        without = monitor_beside(tls, *alice)  # refused by the router: needs no node
        try:
            deadline = time.monotonic() + 30
            while True:
                # no run, so no pose: a short wait, then the nodes it saw (polled below)
                ok = monitor_once(tls, *alice, "--tls-cert", str(pki / "laptop.pem"),
                                  "--tls-key", str(pki / "laptop.key"), wait=1)
                assert ok.returncode == 0, ok.stderr
                if "logger" in json.loads(ok.stdout)["nodes"]:
                    break
                assert time.monotonic() < deadline, "the logger never showed over TLS"
                time.sleep(0.5)
            no_cert = monitor_result(without)
            assert no_cert.returncode == 2 and "refused" in no_cert.stderr, no_cert.stderr
        finally:
            if without.poll() is None:
                without.kill()
                without.wait()
            tok.terminate()
            tok.wait(15)
    finally:
        router.terminate()
        router.wait(15)
