"""The client's link to its router, which zenoh-python reports only when asked.

The rules that judge outages are pure and live in :mod:`bus.outage`; this module only
asks the session.
"""

from __future__ import annotations

import zenoh

__all__ = ["router_zid"]


def router_zid(session: zenoh.Session) -> str | None:
    """The id of the router this client is connected to, or None."""
    try:
        zids = [str(z) for z in session.info.routers_zid()]
    except (zenoh.ZError, RuntimeError):  # the session is closing ("already borrowed")
        return None
    return zids[0] if zids else None
