"""Building zenoh configurations, and an embedded router for local runs."""

from __future__ import annotations

import contextlib
import json
import socket

import zenoh

__all__ = ["client_config", "router_config", "open_router", "free_port"]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago on ``host``."""
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _base(config_file: str | None) -> zenoh.Config:
    return zenoh.Config.from_file(config_file) if config_file else zenoh.Config()


def client_config(connect: list[str], *, config_file: str | None = None) -> zenoh.Config:
    """A zenoh *client* of the given router(s); multicast scouting off.

    Clients route everything through the router, which is what lets the router (and the
    ACLs of the security issue) see and police every message.
    """
    conf = _base(config_file)
    conf.insert_json5("mode", '"client"')
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def router_config(listen: list[str], *, config_file: str | None = None) -> zenoh.Config:
    conf = _base(config_file)
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


@contextlib.contextmanager
def open_router(*, host: str = "127.0.0.1", port: int | None = None,
                config_file: str | None = None):
    """Run an embedded zenoh router in this process; yields its endpoint string."""
    port = port or free_port(host)
    endpoint = f"tcp/{host}:{port}"
    with zenoh.open(router_config([endpoint], config_file=config_file)) as session:
        yield endpoint, session
