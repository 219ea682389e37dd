"""Zenoh authentication and access control for the fleet (docs/security.md, docs/zenoh.md).

Zenoh's user/password authentication (``transport/auth/usrpwd``) and access control
(``access_control``), driven by one **credentials file** per process (JSON, mode 0600):

```json
{"schema": "cduuf.zenoh_auth.v1", "user": "gcs", "password": "<hex>",
 "dictionary_file": "dictionary.txt",
 "acl": {"fleet": "default", "gcs": ["gcs"], "usv": {"usvs": [1, 2, 3, 4, 5, 6]}, "viewer": ["viewer"]}}
```

- ``user`` / ``password``: what this process presents when it opens a link (Zenoh's usrpwd is
  one-way: the side that accepts a link checks the side that opens it).
- ``dictionary_file`` (optional; relative to the credentials file, mode 0600, ``user:password``
  lines): the identities this process accepts links from. With one, every link opened to this
  process must authenticate; give it to the process that listens (the ground station, a router).
- ``acl`` (optional): the access control this process enforces on what it receives, default
  deny: every identity may declare subscribers and queries and receive anything; only the
  identities under ``usv`` may publish, each on ``cduuf/<fleet>/usv/<id>/state`` of its own ids;
  only those under ``gcs`` on ``cduuf/<fleet>/gcs/*``; ``viewer`` identities publish nothing.
  Zenoh can name the remote only on links the remote opened, so a process enforcing an ACL
  must be the one that listens: the ground station in ``cduuf up``, the router across hosts.

:func:`write_credentials` makes a set (``cduuf up`` per run, ``cduuf keys zenoh`` for yours);
:func:`load_auth` reads one; :func:`auth_settings` turns it into Zenoh settings for
:func:`cduuf_mav.zenoh_config.build_config`. Passwords are 32 random bytes in hex; they are
never printed, and :class:`ZenohAuth`'s repr hides them.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cduuf_mav.usv_schema import KEY_ROOT, check_fleet

AUTH_SCHEMA = "cduuf.zenoh_auth.v1"
DICTIONARY_FILE = "dictionary.txt"
_USER_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
_NON_PUT = ("declare_subscriber", "declare_queryable", "query", "reply", "liveliness_token",
            "declare_liveliness_subscriber", "liveliness_query")


class ZenohAuthError(ValueError):
    """A credentials file that cannot be used; the message says which file and why."""


@dataclass(frozen=True)
class AclSpec:
    """Who may publish what (``fleet``: the fleet name; ``gcs``: ground-station users; ``usv``:
    USV users and the USV ids each may publish; ``viewer``: users that publish nothing)."""

    fleet: str
    gcs: tuple[str, ...] = ()
    usv: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    viewer: tuple[str, ...] = ()

    def users(self) -> tuple[str, ...]:
        """Every user the ACL names, sorted."""
        return tuple(sorted({*self.gcs, *self.usv, *self.viewer}))

    def to_json(self) -> dict[str, Any]:
        return {"fleet": self.fleet, "gcs": list(self.gcs), "usv": {u: list(ids) for u, ids in self.usv.items()},
                "viewer": list(self.viewer)}


@dataclass(frozen=True)
class ZenohAuth:
    """A loaded credentials file. ``dictionary_file`` is absolute (or None); ``acl`` may be None."""

    path: Path
    user: str
    password: str = field(repr=False)
    dictionary_file: Path | None = None
    acl: AclSpec | None = None

    def __reduce__(self) -> Any:  # never pickled into a child or a recording by accident
        raise TypeError("ZenohAuth holds a password and is not picklable; pass its path")


def _check_private(p: Path, what: str) -> None:
    try:
        st = p.stat()
    except OSError as exc:
        raise ZenohAuthError(f"{what} {p}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ZenohAuthError(f"{what} {p}: not a regular file")
    if stat.S_IMODE(st.st_mode) & 0o077:
        raise ZenohAuthError(f"{what} {p}: mode {stat.S_IMODE(st.st_mode):04o} lets other users read it; "
                             f"chmod 600 {p}")


def _user(name: object, where: str) -> str:
    if not isinstance(name, str) or not _USER_RE.match(name):
        raise ZenohAuthError(f"{where}: bad user name {name!r} (1-64 of letters, digits, '_', '.', '-')")
    return name


def _acl_from_json(d: object, where: str) -> AclSpec:
    if not isinstance(d, dict):
        raise ZenohAuthError(f"{where}: 'acl' must be an object")
    try:
        fleet = check_fleet(d.get("fleet", ""))
    except ValueError as exc:
        raise ZenohAuthError(f"{where}: acl: {exc}") from None
    usv_raw = d.get("usv", {})
    if not isinstance(usv_raw, dict):
        raise ZenohAuthError(f"{where}: acl.usv must map users to lists of USV ids")
    usv: dict[str, tuple[int, ...]] = {}
    for u, ids in usv_raw.items():
        if not isinstance(ids, list) or not ids or not all(isinstance(i, int) and 1 <= i <= 65535 for i in ids):
            raise ZenohAuthError(f"{where}: acl.usv[{u!r}] must be a non-empty list of USV ids 1..65535")
        usv[_user(u, where)] = tuple(ids)
    lists = {}
    for k in ("gcs", "viewer"):
        v = d.get(k, [])
        if not isinstance(v, list):
            raise ZenohAuthError(f"{where}: acl.{k} must be a list of users")
        lists[k] = tuple(_user(u, where) for u in v)
    return AclSpec(fleet, lists["gcs"], usv, lists["viewer"])


def load_auth(path: str | Path) -> ZenohAuth:
    """Read and check a credentials file (and its dictionary file). Raises ZenohAuthError."""
    p = Path(path).absolute()
    _check_private(p, "Zenoh credentials file")
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise ZenohAuthError(f"Zenoh credentials file {p}: not readable JSON ({exc})") from None
    if not isinstance(d, dict) or d.get("schema") != AUTH_SCHEMA:
        raise ZenohAuthError(f"Zenoh credentials file {p}: expected a JSON object with schema {AUTH_SCHEMA!r}")
    user = _user(d.get("user"), str(p))
    pw = d.get("password")
    if not isinstance(pw, str) or not 16 <= len(pw) <= 256 or ":" in pw or "\n" in pw:
        raise ZenohAuthError(f"Zenoh credentials file {p}: 'password' must be 16-256 characters without ':' or newlines")
    dict_file = None
    if d.get("dictionary_file") is not None:
        if not isinstance(d["dictionary_file"], str):
            raise ZenohAuthError(f"Zenoh credentials file {p}: 'dictionary_file' must be a path")
        dict_file = (p.parent / d["dictionary_file"]).absolute()
        _check_private(dict_file, "Zenoh dictionary file")
    acl = None if d.get("acl") is None else _acl_from_json(d["acl"], str(p))
    if acl is not None and dict_file is None:
        raise ZenohAuthError(f"Zenoh credentials file {p}: an 'acl' needs a 'dictionary_file' (Zenoh names a "
                             "remote only once it has authenticated it)")
    return ZenohAuth(p, user, pw, dict_file, acl)


def acl_config(acl: AclSpec) -> dict[str, Any]:
    """Zenoh's ``access_control`` object for ``acl`` (default deny; see the module docstring)."""
    root = f"{KEY_ROOT}/{acl.fleet}"
    users = list(acl.users())
    rules: list[dict[str, Any]] = [
        {"id": "declare", "messages": list(_NON_PUT), "flows": ["ingress", "egress"], "permission": "allow",
         "key_exprs": ["**"]},
        {"id": "send", "messages": ["put", "delete"], "flows": ["egress"], "permission": "allow", "key_exprs": ["**"]},
    ]
    subjects: list[dict[str, Any]] = [{"id": "all", "usernames": users}]
    policies: list[dict[str, Any]] = [{"rules": ["declare", "send"], "subjects": ["all"]}]
    if acl.gcs:
        rules.append({"id": "gcs_publish", "messages": ["put", "delete"], "flows": ["ingress"], "permission": "allow",
                      "key_exprs": [f"{root}/gcs/*"]})
        subjects.append({"id": "gcs", "usernames": list(acl.gcs)})
        policies.append({"rules": ["gcs_publish"], "subjects": ["gcs"]})
    for n, (user, ids) in enumerate(sorted(acl.usv.items())):
        rules.append({"id": f"usv_publish_{n}", "messages": ["put", "delete"], "flows": ["ingress"],
                      "permission": "allow", "key_exprs": [f"{root}/usv/{i}/state" for i in ids]})
        subjects.append({"id": f"usv_{n}", "usernames": [user]})
        policies.append({"rules": [f"usv_publish_{n}"], "subjects": [f"usv_{n}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def auth_settings(auth: ZenohAuth) -> list[tuple[str, str]]:
    """Zenoh ``(key, json5)`` settings for ``auth``: usrpwd (and the ACL when it has one)."""
    usrpwd: dict[str, str] = {"user": auth.user, "password": auth.password}
    if auth.dictionary_file is not None:
        usrpwd["dictionary_file"] = str(auth.dictionary_file)
    out = [("transport/auth/usrpwd", json.dumps(usrpwd))]
    if auth.acl is not None:
        out.append(("access_control", json.dumps(acl_config(auth.acl))))
    return out


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text.encode())
    finally:
        os.close(fd)


def write_credentials(directory: str | Path, fleet: str, *, gcs: Sequence[str] = ("gcs",),
                      usv: Mapping[str, Sequence[int]], viewer: Sequence[str] = (),
                      router: bool = False) -> dict[str, Path]:
    """Make a set of credentials in ``directory`` (created mode 0700; files 0600, replaced if
    present): ``dictionary.txt`` and ``<user>.json`` for every user, each with a fresh random
    password. The ground-station users' files carry the dictionary and the ACL (they listen);
    the others only their own user and password. With ``router``, the router checks instead:
    ``router.json`` (the dictionary and the ACL, for a cduuf process run as the router) and
    ``zenohd.json5`` (the same as a zenohd configuration file, listening on ``tls/0.0.0.0:7447``
    with ``router.pem`` and ``router.key`` of ``directory``, which you make: docs/zenoh.md), and
    the ground-station files
    carry only their user and password (a client of the router cannot name it, so an ACL there
    would refuse everything the router forwards). Returns {user or "router"/"zenohd": path}."""
    check_fleet(fleet)
    d = Path(directory)
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    acl = AclSpec(fleet, tuple(_user(u, "gcs") for u in gcs),
                  {_user(u, "usv"): tuple(int(i) for i in ids) for u, ids in usv.items()},
                  tuple(_user(u, "viewer") for u in viewer))
    users = acl.users()
    if len(users) != len(gcs) + len(usv) + len(viewer):
        raise ZenohAuthError("a user name appears in more than one role")
    pw = {u: secrets.token_hex(32) for u in (*users, "router")}
    _write_private(d / DICTIONARY_FILE, "".join(f"{u}:{pw[u]}\n" for u in users))
    out: dict[str, Path] = {}
    for u in users:
        doc: dict[str, Any] = {"schema": AUTH_SCHEMA, "user": u, "password": pw[u]}
        if u in acl.gcs and not router:  # with a router, the router checks; the ground station is its client
            doc.update(dictionary_file=DICTIONARY_FILE, acl=acl.to_json())
        _write_private(d / f"{u}.json", json.dumps(doc, indent=1) + "\n")
        out[u] = d / f"{u}.json"
    if router:
        doc = {"schema": AUTH_SCHEMA, "user": "router", "password": pw["router"], "dictionary_file": DICTIONARY_FILE,
               "acl": acl.to_json()}
        _write_private(d / "router.json", json.dumps(doc, indent=1) + "\n")
        out["router"] = d / "router.json"
        here = d.absolute()
        zenohd = {"mode": "router", "listen": {"endpoints": ["tls/0.0.0.0:7447"]},
                  "scouting": {"multicast": {"enabled": False}},
                  "transport": {"auth": {"usrpwd": {"user": "router", "password": pw["router"],
                                                    "dictionary_file": str(here / DICTIONARY_FILE)}},
                                "link": {"tls": {"listen_certificate": str(here / "router.pem"),
                                                 "listen_private_key": str(here / "router.key")}}},
                  "access_control": acl_config(acl)}
        _write_private(d / "zenohd.json5", json.dumps(zenohd, indent=1) + "\n")
        out["zenohd"] = d / "zenohd.json5"
    return out
