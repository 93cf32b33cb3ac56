"""The shipped scenarios, as package data: ``viscover run scene_b`` works from anywhere.

:func:`resolve` turns what a user typed into a file: an existing path wins; otherwise a
shipped name (``scene_b`` or ``scene_b.json``).
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

__all__ = ["names", "resolve", "shipped"]


def _dir():
    return files(__name__)


def names() -> list[str]:
    """Names of the shipped scenarios, sorted."""
    return sorted(p.name[:-5] for p in _dir().iterdir() if p.name.endswith(".json"))


def shipped(name: str) -> Path | None:
    """The file of a shipped scenario, or None."""
    stem = name[:-5] if name.endswith(".json") else name
    if "/" in stem or "\\" in stem or stem not in names():
        return None
    return Path(str(_dir() / f"{stem}.json"))


def resolve(text: str) -> Path:
    """A path the user gave, or the shipped scenario of that name; the path unchanged
    (for the caller's error message) if neither exists."""
    p = Path(text)
    if p.exists():
        return p
    found = shipped(p.name) if p.parent in (Path("."), Path("scenarios")) else None
    return found if found is not None else p
