"""Building zenoh configurations, and an embedded router for local runs."""

from __future__ import annotations

import contextlib
import json
import re
import socket

import zenoh

__all__ = ["client_config", "router_config", "open_router", "free_port", "render_template",
           "add_zenoh_arguments", "connect_endpoints"]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago on ``host``."""
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _base(config_file: str | None, *, role: str | None = None,
          ident: int | None = None) -> zenoh.Config:
    """Load a config file; with ``role``, ``${ROLE}``/``${ID}`` in it are filled in first
    (one template gives every process its own credentials, e.g. for an ACL)."""
    if not config_file:
        return zenoh.Config()
    if role is None:
        return zenoh.Config.from_file(config_file)
    import os
    import tempfile

    with open(config_file, encoding="utf-8") as f:
        text = render_template(f.read(), role=role, ident=ident)
    fd, path = tempfile.mkstemp(suffix=".json5")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        return zenoh.Config.from_file(path)
    finally:
        os.unlink(path)


class RouterUnreachable(ConnectionError):
    """No zenoh router answered at the endpoints; ``str()`` is one line naming them.
    ``usage_error``: the CLI's one error path prints it as a user error (exit 2) without
    importing this module (and zenoh) to know the class."""

    usage_error = True


def open_client(conf: zenoh.Config, endpoints) -> zenoh.Session:
    """``zenoh.open(conf)`` for a client of ``endpoints``: a router that does not answer is
    :class:`RouterUnreachable` (one line, for the CLI), not zenoh's error with its source
    location."""
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        what = " ".join(str(exc).split(" at /")[0].split())[:200]
        raise RouterUnreachable(f"--connect {','.join(endpoints) or '(default)'}: no zenoh "
                                f"router answers there ({what})") from None


def client_config(connect: list[str], *, config_file: str | None = None,
                  role: str | None = None, ident: int | None = None) -> zenoh.Config:
    """A zenoh *client* of the given router(s); multicast scouting off.

    Clients route everything through the router, which is what lets the router (and the
    ACLs of the security issue) see and police every message.
    """
    conf = _base(config_file, role=role, ident=ident)
    conf.insert_json5("mode", '"client"')
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if not _has(conf, "connect/retry"):
        # after the router restarts, retry every 0.2-1 s (zenoh's default backs off to
        # ~4 s, measured): the swarm holds still until everyone is back
        conf.insert_json5("connect/retry", json.dumps(RECONNECT))
    _no_shared_memory(conf, config_file)
    return conf


def _no_shared_memory(conf: zenoh.Config, config_file: str | None) -> None:
    """Measured in the 64-agent soak: zenoh moves messages over 3 KB between processes on
    one host through a shared-memory pool, and a process that maps one grows by ~27 MB of
    RSS (a /dev/shm/*.zenoh segment and a thread) at once. Our messages are small and the
    swarm spans hosts; plain TCP costs nothing measurable. A config file with a
    ``shared_memory`` section keeps zenoh's handling of it (a mention in a comment is
    not one)."""
    if config_file:
        with open(config_file, encoding="utf-8") as f:
            if _SHM_KEY.search(_strip_json5_comments(f.read())):
                return
    conf.insert_json5("transport/shared_memory/enabled", "false")


_SHM_KEY = re.compile(r"""\bshared_memory["']?\s*:""")


def _strip_json5_comments(text: str) -> str:
    """JSON5 text without its comments (``//`` inside a quoted string is kept)."""
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    return re.sub(r"""("(?:[^"\\\n]|\\.)*"|'(?:[^'\\\n]|\\.)*')|//[^\n]*""",
                  lambda mt: mt.group(1) or "", text)


RECONNECT = {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2}


def _has(conf: zenoh.Config, key: str) -> bool:
    try:
        return conf.get_json(key) not in ("null", "", None)
    except Exception:  # noqa: BLE001 - absent keys raise in some zenoh versions
        return False


def router_config(listen: list[str], *, config_file: str | None = None) -> zenoh.Config:
    conf = _base(config_file)
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    _no_shared_memory(conf, config_file)
    return conf


@contextlib.contextmanager
def open_router(*, host: str = "127.0.0.1", port: int | None = None,
                config_file: str | None = None, scheme: str = "tcp"):
    """Run an embedded zenoh router in this process; yields (client endpoint, session).

    ``scheme="tls"`` listens with TLS (the config file must name the listening key and
    certificate); clients then connect to ``tls/localhost:PORT`` so that the certificate's
    name can be checked.
    """
    port = port or free_port(host)
    with zenoh.open(router_config([f"{scheme}/{host}:{port}"], config_file=config_file)) as session:
        client_host = "localhost" if scheme == "tls" else host
        yield f"{scheme}/{client_host}:{port}", session


def add_zenoh_arguments(ap, *, endpoint=None, config=None) -> None:
    """--connect and --zenoh-config, shared by agentd and worldsim. ``endpoint`` and
    ``config``: the argparse types that check them (the daemons give control.cliargs')."""
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", type=endpoint,
                    help="zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (repeatable; "
                         "default: $VISCOVER_CONNECT, comma-separated)")
    ap.add_argument("--zenoh-config", metavar="FILE", type=config,
                    help="zenoh client config (JSON5); ${ROLE} and ${ID} are filled in")


def connect_endpoints(args) -> list[str]:
    """--connect, else $VISCOVER_CONNECT (how compose points the services at the router)."""
    import os

    return args.connect or [e for e in os.environ.get("VISCOVER_CONNECT", "").split(",") if e]


def render_template(text: str, *, role: str, ident: int | None = None) -> str:
    """Fill ``${ROLE}`` and ``${ID}`` in a zenoh config template (per-process identity)."""
    return text.replace("${ROLE}", role).replace("${ID}", "" if ident is None else str(ident))
