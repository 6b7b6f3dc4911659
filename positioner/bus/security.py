"""Who may reach the bus (DESIGN.md section 8): credentials for clients, and the router's
authentication and access control, from one TOML file that ``positioner router --config`` and
``positioner run --router-config`` read.

The rules are zenoh's own (1.10: ``transport/auth/usrpwd`` and ``access_control``), built here
from three roles, each bound to user names:

- ``node`` may put, subscribe, query, serve and declare liveliness everywhere under its rig;
- ``monitor`` may subscribe, query and take liveliness, and put nothing;
- ``operator`` is a monitor that may also put on ``setpoint/**``.

Everything else is denied, in both directions, so a monitor's put on ``command/**`` is dropped
by the router before any node sees it (measured: the node's subscriber on ``positioner/sim0/**``
receives the operator's setpoint and nothing of the monitor's). Listening beyond loopback needs
users (user/password) or TLS with client certificates; ``insecure = true`` waives that for a
closed lab network, and the router says so when it starts.

The file::

    listen = ["tcp/0.0.0.0:7447"]   # endpoints; default tcp/127.0.0.1:7447
    rig = "sim0"                    # the rig the roles cover ("*": every rig)
    insecure = false

    [[users]]
    name = "rig"
    role = "node"
    password_file = "rig.pw"        # first line is the password; relative to this file

    [tls]                           # optional, for tls/ endpoints
    root_ca_certificate = "ca.pem"
    listen_certificate = "router.pem"
    listen_private_key = "router-key.pem"
    client_auth = true              # mTLS: clients must present a certificate of this CA
"""

from __future__ import annotations

import os
import re
import tempfile
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "ROLES",
    "Credentials",
    "RouterConfig",
    "User",
    "acl_config",
    "client_overrides",
    "credential_problem",
    "is_local",
]

ROLES = ("node", "monitor", "operator")
DEFAULT_PORT = 7447  # zenoh's own default port, on loopback (DESIGN.md section 8)
DEFAULT_LISTEN = f"tcp/127.0.0.1:{DEFAULT_PORT}"
_LOOPBACK_HOSTS = ("localhost", "[::1]", "::1")
# user names and endpoints, matched whole (fullmatch: ``$`` alone lets a trailing newline in)
NAME_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
_RIG_RE = re.compile(r"\*|[A-Za-z0-9_\-]{1,64}")
ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|unixsock-stream|ws)/\S+")
_TOP_KEYS = {"listen", "rig", "insecure", "users", "tls"}
_USER_KEYS = {"name", "role", "password_file", "cert_common_name"}
_TLS_KEYS = {"root_ca_certificate", "listen_certificate", "listen_private_key", "client_auth"}

# zenoh 1.10's message kinds (AclMessage) for each role; ingress = from the client to the router,
# egress = from the router to the client
_ALL = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
        "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]
_READ_IN = ["declare_subscriber", "query", "liveliness_query", "declare_liveliness_subscriber"]
_READ_OUT = ["put", "delete", "reply", "liveliness_token", "declare_queryable"]


def is_local(endpoint: str) -> bool:
    """Whether ``endpoint`` is reachable from this host only (loopback or a unix socket)."""
    proto, _, addr = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return True
    host = addr.split("?", 1)[0].split("#", 1)[0].rsplit(":", 1)[0]
    return host.startswith("127.") or host in _LOOPBACK_HOSTS


@dataclass(frozen=True)
class Credentials:
    """A Zenoh user/password a client session presents to the router."""

    user: str
    password: str

    @classmethod
    def from_file(cls, user: str, password_file: str | os.PathLike[str]) -> Credentials:
        """The password is the file's first line (so it stays out of ``ps`` and shell history)."""
        if not NAME_RE.fullmatch(user or ""):
            raise ValueError(f"user name {user!r}: 1-64 letters, digits, '_', '.' or '-'")
        return cls(user, _read_password(Path(password_file)))

    def overrides(self) -> dict[str, object]:
        """Config entries for :class:`positioner.bus.zenoh_session.ZenohBus`."""
        return {"transport/auth/usrpwd/user": self.user,
                "transport/auth/usrpwd/password": self.password}


def _read_password(path: Path) -> str:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"password file {path}: {getattr(e, 'strerror', None) or e}") from None
    lines = text.splitlines()
    password = lines[0].strip() if lines else ""
    if not password:
        raise ValueError(f"password file {path} is empty")
    if ":" in password:
        raise ValueError(f"password file {path}: the password may not contain ':'")
    return password


def client_overrides(user: str | None, password_file: str | os.PathLike[str] | None,
                     tls_ca: str | os.PathLike[str] | None = None,
                     tls_cert: str | os.PathLike[str] | None = None,
                     tls_key: str | os.PathLike[str] | None = None) -> dict[str, object]:
    """A client's credentials as ZenohBus ``config_overrides``: ``--user U --password-file F``
    (both or neither), and for ``tls/`` endpoints ``--tls-ca`` (the CA the router's certificate
    is checked against) with, where the router asks for client certificates,
    ``--tls-cert``/``--tls-key`` (both or neither)."""
    out: dict[str, object] = {}
    flags = {"user": "--user", "password_file": "--password-file", "tls_ca": "--tls-ca",
             "tls_cert": "--tls-cert", "tls_key": "--tls-key"}
    problem = credential_problem(user, password_file, tls_ca, tls_cert, tls_key)
    if problem is not None:
        raise ValueError(problem[1].format_map(flags))
    if user is not None and password_file is not None:
        out.update(Credentials.from_file(user, password_file).overrides())
    for flag, path in (("--tls-ca", tls_ca), ("--tls-cert", tls_cert), ("--tls-key", tls_key)):
        if path is not None and not Path(path).is_file():
            raise ValueError(f"{flag} {path}: no such file")
    if tls_ca is not None:
        out["transport/link/tls/root_ca_certificate"] = str(Path(tls_ca).resolve())
    if tls_cert is not None and tls_key is not None:
        out["transport/link/tls/connect_certificate"] = str(Path(tls_cert).resolve())
        out["transport/link/tls/connect_private_key"] = str(Path(tls_key).resolve())
        out["transport/link/tls/enable_mtls"] = True
    return out


def credential_problem(user: object, password_file: object, tls_ca: object = None,
                       tls_cert: object = None, tls_key: object = None
                       ) -> tuple[str, str] | None:
    """The first rule a client's credential options break, as (the option at fault, why), or
    None. ``why`` names the options as ``{user}``, ``{password_file}``, ``{tls_ca}``,
    ``{tls_cert}`` and ``{tls_key}``, for the caller to spell (flags, or run config keys)."""
    if (user is None) != (password_file is None):
        return ("password_file" if user is not None else "user",
                "{user} and {password_file} go together")
    if (tls_cert is None) != (tls_key is None):
        return ("tls_key" if tls_cert is not None else "tls_cert",
                "{tls_cert} and {tls_key} go together")
    if tls_cert is not None and tls_ca is None:
        return "tls_ca", "{tls_cert} needs {tls_ca} (the CA of the router's certificate)"
    return None


@dataclass(frozen=True)
class User:
    name: str
    role: str
    password_file: Path | None = None
    cert_common_name: str | None = None

    def credentials(self) -> Credentials:
        if self.password_file is None:
            raise ValueError(f"user {self.name!r} has no password_file")
        return Credentials(self.name, _read_password(self.password_file))


@dataclass(frozen=True)
class RouterConfig:
    """A validated router configuration (see the module docstring for the file)."""

    listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    rig: str = "*"
    insecure: bool = False
    users: tuple[User, ...] = ()
    tls: Mapping[str, object] = field(default_factory=dict)
    source: Path | None = None

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> RouterConfig:
        path = Path(path)
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except OSError as e:
            raise ValueError(f"router config {path}: {e.strerror or e}") from None
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"router config {path}: not TOML ({e})") from None
        return cls.from_dict(doc, base=path.parent, source=path)

    @classmethod
    def from_dict(cls, doc: Mapping[str, object], *, base: Path = Path("."),
                  source: Path | None = None) -> RouterConfig:
        where = f"router config {source}" if source else "router config"

        def bad(what: str) -> ValueError:
            return ValueError(f"{where}: {what}")

        unknown = sorted(set(doc) - _TOP_KEYS)
        if unknown:
            raise bad(f"unknown key {unknown[0]!r} (known: {', '.join(sorted(_TOP_KEYS))})")
        listen = doc.get("listen", [DEFAULT_LISTEN])
        if isinstance(listen, str):
            listen = [listen]
        if not isinstance(listen, list) or not listen or not all(
                isinstance(e, str) and ENDPOINT_RE.fullmatch(e) for e in listen):
            raise bad(f"listen = {listen!r}: a list of endpoints such as \"tcp/0.0.0.0:7447\"")
        rig = doc.get("rig", "*")
        if not isinstance(rig, str) or not _RIG_RE.fullmatch(rig):
            raise bad(f"rig = {rig!r}: a rig name or \"*\"")
        insecure = doc.get("insecure", False)
        if not isinstance(insecure, bool):
            raise bad(f"insecure = {insecure!r}: true or false")
        raw_users = doc.get("users", [])
        if not isinstance(raw_users, list):
            raise bad("users: a list of [[users]] tables")
        users: list[User] = []
        for i, u in enumerate(raw_users):
            if not isinstance(u, dict):
                raise bad(f"users[{i}]: a table with name, role, password_file")
            extra = sorted(set(u) - _USER_KEYS)
            if extra:
                raise bad(f"users[{i}]: unknown key {extra[0]!r}")
            name, role = u.get("name"), u.get("role")
            if not isinstance(name, str) or not NAME_RE.fullmatch(name):
                raise bad(f"users[{i}].name = {name!r}: 1-64 letters, digits, '_', '.' or '-'")
            if role not in ROLES:
                raise bad(f"user {name!r}: role {role!r} is not one of {', '.join(ROLES)}")
            pw, cn = u.get("password_file"), u.get("cert_common_name")
            if pw is None and cn is None:
                raise bad(f"user {name!r}: needs password_file (or cert_common_name with TLS)")
            pw_path = None
            if pw is not None:
                if not isinstance(pw, str):
                    raise bad(f"user {name!r}: password_file must be a path")
                pw_path = (base / pw).resolve()
                try:
                    _read_password(pw_path)
                except ValueError as e:
                    raise bad(f"user {name!r}: {e}") from None
            if cn is not None and not isinstance(cn, str):
                raise bad(f"user {name!r}: cert_common_name must be a string")
            users.append(User(name, role, pw_path, cn))
        names = [u.name for u in users]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise bad(f"user {dup[0]!r} appears twice")
        tls = doc.get("tls", {})
        if not isinstance(tls, dict):
            raise bad("tls: a table")
        extra = sorted(set(tls) - _TLS_KEYS)
        if extra:
            raise bad(f"tls: unknown key {extra[0]!r} (known: {', '.join(sorted(_TLS_KEYS))})")
        tls_paths: dict[str, object] = {}
        for k, v in tls.items():
            if k == "client_auth":
                if not isinstance(v, bool):
                    raise bad(f"tls.client_auth = {v!r}: true or false")
                tls_paths[k] = v
                continue
            p = (base / str(v)).resolve()
            if not p.is_file():
                raise bad(f"tls.{k}: no such file {p}")
            tls_paths[k] = p
        if tls_paths and not {"listen_certificate", "listen_private_key"} <= set(tls_paths):
            raise bad("tls needs listen_certificate and listen_private_key")
        if any(e.startswith(("tls/", "quic/")) for e in listen) and not tls_paths:
            raise bad("a tls/ endpoint needs a [tls] table with the router's certificate")
        cfg = cls(tuple(listen), rig, insecure, tuple(users), tls_paths, source)
        cfg.check_exposure()
        return cfg

    @property
    def authenticated(self) -> bool:
        """Clients prove who they are: user/password, or client certificates (mTLS)."""
        return any(u.password_file for u in self.users) or bool(
            self.tls.get("client_auth") and "root_ca_certificate" in self.tls)

    def exposed(self) -> list[str]:
        return [e for e in self.listen if not is_local(e)]

    def check_exposure(self) -> None:
        """Listening beyond loopback without credentials is refused, unless ``insecure``."""
        exposed = self.exposed()
        if exposed and not self.authenticated and not self.insecure:
            raise ValueError(
                f"router would listen beyond loopback on {', '.join(exposed)} without "
                "credentials: add [[users]] (user/password) or [tls] with client_auth, or set "
                "insecure = true for a closed lab network")

    def node_user(self) -> User | None:
        """The first ``node`` user with a password: what the launcher's nodes log in as."""
        return next((u for u in self.users if u.role == "node" and u.password_file), None)

    def warning(self) -> str | None:
        if self.insecure and self.exposed() and not self.authenticated:
            return (f"INSECURE: listening on {', '.join(self.exposed())} without credentials; "
                    "anyone who reaches it can read and move the stage")
        return None

    def overrides(self, secrets_dir: Path | None = None) -> dict[str, object]:
        """The zenoh config entries of this router. The user/password dictionary is written to
        ``secrets_dir`` (default: a new private temporary directory) as zenoh reads it from a
        file; the caller removes it when the router stops."""
        out: dict[str, object] = {}
        pw_users = [u for u in self.users if u.password_file]
        if pw_users:
            d = secrets_dir or Path(tempfile.mkdtemp(prefix="positioner-router-"))
            d.mkdir(mode=0o700, parents=True, exist_ok=True)
            d.chmod(0o700)
            dictionary = d / "users.txt"
            fd = os.open(dictionary, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                for u in pw_users:
                    f.write(f"{u.name}:{u.credentials().password}\n")
            out["transport/auth/usrpwd/dictionary_file"] = str(dictionary)
        for k, v in self.tls.items():
            if k == "client_auth":
                out["transport/link/tls/enable_mtls"] = bool(v)
            else:
                out[f"transport/link/tls/{k}"] = str(v)
        if self.users:
            out["access_control"] = acl_config(self.rig, self.users)
        return out


def acl_config(rig: str, users: Iterable[User]) -> dict[str, object]:
    """zenoh ``access_control`` for the three roles, default deny."""
    under = f"positioner/{rig}/**"
    setpoints = f"positioner/{rig}/setpoint/**"
    rules = [
        {"id": "node", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": _ALL, "key_exprs": [under]},
        {"id": "read-in", "permission": "allow", "flows": ["ingress"],
         "messages": _READ_IN, "key_exprs": [under]},
        {"id": "read-out", "permission": "allow", "flows": ["egress"],
         "messages": _READ_OUT, "key_exprs": [under]},
        {"id": "setpoint-in", "permission": "allow", "flows": ["ingress"],
         "messages": ["put"], "key_exprs": [setpoints]},
    ]
    by_role: dict[str, list[User]] = {r: [] for r in ROLES}
    for u in users:
        by_role[u.role].append(u)
    grants = {"node": ["node"], "monitor": ["read-in", "read-out"],
              "operator": ["read-in", "read-out", "setpoint-in"]}
    subjects, policies = [], []
    for role, members in by_role.items():
        names = [u.name for u in members if u.password_file]
        cns = [u.cert_common_name for u in members if u.cert_common_name]
        for kind, values in (("usernames", names), ("cert_common_names", cns)):
            if values:
                sid = f"{role}-{kind}"
                subjects.append({"id": sid, kind: values})
                policies.append({"id": f"{sid}-policy", "rules": grants[role],
                                 "subjects": [sid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}
