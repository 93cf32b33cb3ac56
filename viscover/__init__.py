"""viscover: distributed coverage control on visibility-limited Voronoi cells.

The import packages live under this namespace (``viscover.geometry``,
``viscover.agentd``, ...); in the repository they are the top-level folders, mapped
by setuptools' ``package-dir`` (see pyproject.toml).
"""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("viscover")
except PackageNotFoundError:  # pragma: no cover - running from a tree that is not installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
