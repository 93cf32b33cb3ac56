"""The bus: what carries a run's messages, and the pure rules around it.

* :mod:`.events`, :mod:`.outage`: the vocabulary between cores and drivers, and the
  router-outage rules (pure: no zenoh);
* :mod:`.memory`: an in-memory bus with zenoh's semantics (pure);
* :mod:`.driver`, :mod:`.config`, :mod:`.link`, :mod:`.publishers`: zenoh sessions,
  configuration, the embedded router and the shell that runs a core over zenoh.

Importing this package imports no zenoh; the zenoh helpers load on first use.
"""

__all__ = ["client_config", "router_config", "open_router", "free_port"]


def __getattr__(name):
    if name in __all__:
        from . import config

        return getattr(config, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
