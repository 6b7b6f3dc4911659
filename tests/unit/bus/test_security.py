"""The router's config: users and roles, credentials, exposure (DESIGN.md section 8)."""

from __future__ import annotations

from pathlib import Path

import pytest

from positioner.bus.security import (
    Credentials,
    RouterConfig,
    acl_config,
    client_overrides,
    is_local,
)


def _config(tmp: Path, body: str) -> Path:
    (tmp / "rig.pw").write_text("s3cret\n")
    (tmp / "mon.pw").write_text("watch\n")
    p = tmp / "router.toml"
    p.write_text(body)
    return p


USERS = '''
[[users]]
name = "rig"
role = "node"
password_file = "rig.pw"

[[users]]
name = "alice"
role = "monitor"
password_file = "mon.pw"
'''


def test_a_config_with_users_may_listen_beyond_loopback(tmp_path: Path) -> None:
    cfg = RouterConfig.load(_config(tmp_path, 'listen = ["tcp/0.0.0.0:7447"]\nrig = "sim0"\n'
                                    + USERS))
    assert cfg.exposed() == ["tcp/0.0.0.0:7447"] and cfg.authenticated
    assert cfg.node_user() is not None and cfg.node_user().name == "rig"  # type: ignore[union-attr]
    over = cfg.overrides(tmp_path / "secrets")
    dictionary = Path(over["transport/auth/usrpwd/dictionary_file"])
    assert dictionary.read_text() == "rig:s3cret\nalice:watch\n"
    assert dictionary.stat().st_mode & 0o077 == 0  # the passwords are readable by us only
    assert over["access_control"]["default_permission"] == "deny"


@pytest.mark.parametrize("body, needle", [
    ('listen = ["tcp/0.0.0.0:7447"]\n', "without credentials"),
    ('colour = "red"\n', "unknown key 'colour'"),
    ('listen = "http://x"\n', "listen"),
    ('[[users]]\nname = "bob"\nrole = "admin"\npassword_file = "rig.pw"\n', "role 'admin'"),
    ('[[users]]\nname = "bob"\nrole = "node"\npassword_file = "nope.pw"\n', "nope.pw"),
    ('[[users]]\nname = "bob"\nrole = "node"\n', "needs password_file"),
    ('[[users]]\nname = "b b"\nrole = "node"\npassword_file = "rig.pw"\n', "users[0].name"),
    (USERS + USERS, "appears twice"),
    ('listen = ["tls/0.0.0.0:7447"]\n' + USERS, "tls/ endpoint needs"),
    ('insecure = "yes"\n', "insecure"),
    ('[tls]\nlisten_certificate = "missing.pem"\n', "missing.pem"),
    ("not toml [", "not TOML"),
])
def test_bad_configs_are_refused_in_one_line(tmp_path: Path, body: str, needle: str) -> None:
    with pytest.raises(ValueError, match="router") as e:
        RouterConfig.load(_config(tmp_path, body))
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_insecure_allows_an_open_listener_and_says_so(tmp_path: Path) -> None:
    cfg = RouterConfig.load(_config(tmp_path, 'listen = ["tcp/0.0.0.0:7447"]\ninsecure = true\n'))
    warning = cfg.warning()
    assert warning is not None and "INSECURE" in warning
    assert "access_control" not in cfg.overrides()  # no users: no roles to tell apart
    assert RouterConfig().warning() is None  # loopback only: nothing to warn about


def test_monitors_put_nothing_and_operators_only_setpoints() -> None:
    """DESIGN.md section 8 / issue 9: ``monitor`` subscribes, queries and takes liveliness and
    puts nothing; ``operator`` may also put on ``setpoint/**``; ``node`` everything of its rig."""
    from positioner.bus.security import User
    acl = acl_config("sim0", [User("n", "node", Path("x")), User("m", "monitor", Path("x")),
                              User("o", "operator", Path("x"))])
    rules = {r["id"]: r for r in acl["rules"]}
    grants = {p["subjects"][0].split("-")[0]: p["rules"] for p in acl["policies"]}

    def may(role: str, message: str, key: str, flow: str = "ingress") -> bool:
        from positioner.bus.protocol import matches
        return any(message in rules[r]["messages"] and flow in rules[r]["flows"]
                   and any(matches(k, key) for k in rules[r]["key_exprs"])
                   for r in grants[role])

    for key in ("command/currents", "setpoint/pose", "calibration", "events"):
        assert not may("monitor", "put", f"positioner/sim0/{key}")
    assert may("monitor", "declare_subscriber", "positioner/sim0/truth/pose")
    assert may("monitor", "query", "positioner/sim0/calibration")
    assert may("monitor", "put", "positioner/sim0/truth/pose", "egress")  # data reaches it
    assert may("operator", "put", "positioner/sim0/setpoint/pose")
    assert not may("operator", "put", "positioner/sim0/command/currents")
    assert may("node", "put", "positioner/sim0/command/currents")
    assert not may("node", "put", "positioner/other/command/currents")


def test_credentials_come_from_a_file_and_go_together(tmp_path: Path) -> None:
    pw = tmp_path / "pw"
    pw.write_text("hunter2\nignored\n")
    assert Credentials.from_file("alice", pw) == Credentials("alice", "hunter2")
    assert client_overrides(None, None) == {}
    with pytest.raises(ValueError, match="go together"):
        client_overrides("alice", None)
    (tmp_path / "empty").write_text("")
    with pytest.raises(ValueError, match="empty"):
        Credentials.from_file("alice", tmp_path / "empty")


@pytest.mark.parametrize("endpoint, local", [
    ("tcp/127.0.0.1:7447", True), ("tcp/localhost:1", True), ("tcp/[::1]:7447", True),
    ("unixsock-stream//tmp/x.sock", True), ("tcp/0.0.0.0:7447", False),
    ("tcp/10.0.0.2:7447", False), ("tls/example.org:7447", False),
])
def test_what_counts_as_loopback(endpoint: str, local: bool) -> None:
    assert is_local(endpoint) is local
