"""Zenoh plumbing shared by agentd, worldsim and the launcher (config, router, counting).

Config stays at the edge: daemons receive a finished ``zenoh.Config`` built here from
the command line (``--connect``, ``--zenoh-config FILE``).
"""

from .config import client_config, free_port, open_router, router_config

__all__ = ["client_config", "router_config", "open_router", "free_port"]
