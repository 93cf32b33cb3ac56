"""viscover: distributed coverage control on visibility-limited Voronoi cells.

The import packages live under this namespace (``viscover.geometry``,
``viscover.agentd``, ...); in the repository they are the top-level folders, mapped
by setuptools' ``package-dir`` (see pyproject.toml).
"""

__all__ = ["__version__"]


def __getattr__(name):
    # read on first use, not at import: every process of a run imports this package, and
    # a Ctrl-C during a slow import (importlib.metadata) would be a traceback
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            v = version("viscover")
        except PackageNotFoundError:  # pragma: no cover - a tree that is not installed
            v = "0+unknown"
        globals()["__version__"] = v
        return v
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
