"""The command line's value types and its error format, shared by every parser.

``viscover`` and each of its commands, ``agentd`` and ``worldsim`` build their parsers
from these, so a value means the same everywhere and is refused the same way: before
anything starts, with one line that names the option and the problem, and exit status 2.

* :class:`ArgumentParser`: argparse with one-line errors (``prog: error: message``, no
  usage block; the usage is for ``--help``).
* value types for ``add_argument(type=...)``: :class:`Number` (``positive_int``,
  ``nonnegative_int``, ``positive_float``, ``nonnegative_float``, ``finite_float``),
  :class:`IntList`, :class:`ChoiceList`, :class:`OutputFile`, :class:`OutputDir`,
  :class:`InputFile`, :class:`ScenarioFile`, :class:`Json5File`, :class:`Endpoint`,
  :class:`RunId`, :class:`HostPort`, :class:`SpawnSpec`, :class:`RetireSpec`. Each
  returns the value (a path or a list as the text the user gave, so the commands read it
  as before) or raises ``argparse.ArgumentTypeError`` with one line. Their attributes
  (``kind``, bounds, suffixes) say what they accept, for tests that derive bad values.
* :func:`check_paths`: after parsing, no output path may be an input file, nor another
  output (an input is never overwritten).
* :func:`read_json`: a JSON file as one-line errors (not UTF-8, nested too deep, not JSON).
* :func:`add_common_arguments`: ``-q/--quiet``, ``-v/--verbose``, ``--log-level`` and
  ``--debug``, the same on every command; :func:`log_level` turns them into a level.

Nothing here starts anything: a check may create and remove one empty probe file in an
output's folder (the only honest test that it can be written), nothing else.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import tempfile
from pathlib import Path

__all__ = ["UsageError", "ArgumentParser", "one_line", "needless", "Number", "positive_int",
           "nonnegative_int", "positive_float", "nonnegative_float", "finite_float",
           "IntList", "ChoiceList", "OutputFile", "OutputDir", "InputFile", "ScenarioFile",
           "Json5File", "Endpoint", "RunId", "HostPort", "SpawnSpec", "RetireSpec",
           "IMAGE_SUFFIXES", "ANIMATION_SUFFIXES", "LOG_LEVELS", "MAX_WORKERS", "MAX_BEAMS", "check_paths",
           "check_overlap", "check_planned_outputs", "check_output_file", "check_output_dir", "read_json",
           "add_common_arguments", "log_level", "parser_of", "guarded", "exit_status"]

#: what matplotlib writes with the packages viscover depends on (pillow for jpg, webp)
IMAGE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".webp", ".tif", ".tiff", ".eps",
                  ".ps")
ANIMATION_SUFFIXES = (".gif", ".mp4")
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
#: --workers: forking more processes than this is a typo, not a plan
MAX_WORKERS = 256
#: --beams: a lidar with more beams than this is a typo (each beam is a ray cast per tick)
MAX_BEAMS = 100_000

#: JSON inputs (scenarios, positions) are shallow; deeper nesting is refused, not recursed
MAX_JSON_DEPTH = 32
MAX_JSON_BYTES = 64 * 1024 * 1024


class UsageError(ValueError):
    """A value the user gave that cannot be used: ``str()`` is one line; exit status 2."""


def one_line(text) -> str:
    """``text`` as one line: line breaks become "; ", runs of blanks one space."""
    parts = [p.strip() for p in str(text).splitlines() if p.strip()]
    return re.sub(r"\s+", " ", "; ".join(parts)) or "unknown error"


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose errors are one line, ``PROG: error: MESSAGE``, exit status 2.

    PROG is the program (``viscover``, not ``viscover run``: every error of the CLI
    starts the same way). The usage block is printed for ``--help`` only. Subparsers made
    with ``add_subparsers().add_parser`` are of this class too (argparse's default).
    """

    def error(self, message):
        prog = self.prog.split()[0] if self.prog else "error"
        self.exit(2, f"{prog}: error: {one_line(message)}\n")


def _fail(message: str):
    raise argparse.ArgumentTypeError(one_line(message))


def needless(checks) -> str | None:
    """The one-line complaint about the first option given where it does nothing, or
    None. ``checks``: (flag, value, used, needs) with ``value`` None for an option not
    given (its parser default is None, filled in after the check)."""
    for flag, value, used, needs in checks:
        if value is not None and not used:
            return f"{flag} needs {needs} (without it the option does nothing)"
    return None


# -- numbers -----------------------------------------------------------------------------

class Number:
    """A finite int or float within bounds: ``Number(integer=True, minimum=1)`` is ``>= 1``,
    ``Number(minimum=0, strict=True)`` is ``> 0``; NaN and infinities are always refused."""

    kind = "number"

    def __init__(self, *, integer: bool = False, minimum: float | None = None,
                 strict: bool = False, maximum: float | None = None):
        self.integer = integer
        self.minimum = minimum
        self.strict = strict
        self.maximum = maximum

    def bounds(self) -> str:
        """``> 0``, ``>= 3 and <= 100000``, or ""."""
        out = []
        if self.minimum is not None:
            out.append(f"{'>' if self.strict else '>='} {self.minimum:g}")
        if self.maximum is not None:
            out.append(f"<= {self.maximum:g}")
        return " and ".join(out)

    def describe(self) -> str:
        what = "an integer" if self.integer else "a finite number"
        return f"{what} {self.bounds()}".strip()

    def __call__(self, text):
        s = str(text).strip()
        try:
            v = int(s, 10) if self.integer else float(s)
        except ValueError:
            _fail(f"must be {self.describe()}, got {text!r}")
        if not self.integer and not math.isfinite(v):
            _fail(f"must be {self.describe()}, got {text!r}")
        if self.minimum is not None and (v <= self.minimum if self.strict else v < self.minimum):
            _fail(f"must be {self.describe()}, got {text!r}")
        if self.maximum is not None and v > self.maximum:
            _fail(f"must be {self.describe()}, got {text!r}")
        return v

    def __repr__(self):
        return f"Number({self.describe()})"


positive_int = Number(integer=True, minimum=1)
nonnegative_int = Number(integer=True, minimum=0)
positive_float = Number(minimum=0, strict=True)
nonnegative_float = Number(minimum=0)
finite_float = Number()


class IntList:
    """Comma-separated integers within bounds (``4,8,16``); returns the text normalised
    (``"4,8,16"``: the commands split it as before)."""

    kind = "int_list"

    def __init__(self, *, minimum: int = 1, maximum: int | None = None):
        self.item = Number(integer=True, minimum=minimum, maximum=maximum)

    def __call__(self, text):
        items = str(text).split(",")
        out = []
        for it in items:
            try:
                out.append(self.item(it))
            except argparse.ArgumentTypeError:
                _fail(f"must be comma-separated integers {self.item.bounds()}, got {text!r}")
        return ",".join(str(v) for v in out)


class ChoiceList:
    """Comma-separated names, each one of ``choices`` (``scene_a,scene_b``); returns the
    text as given."""

    kind = "choice_list"

    def __init__(self, choices):
        self.choices = list(choices)

    def __call__(self, text):
        items = str(text).split(",")
        for k, it in enumerate(items):
            if it not in self.choices:
                _fail(f"unknown name {it!r} (known: {', '.join(self.choices)})")
            if it in items[:k]:
                _fail(f"{it!r} is given twice (it would run twice)")
        return str(text)


# -- paths -------------------------------------------------------------------------------

def _probe_writable(folder: Path) -> str | None:
    """Why nothing can be created in ``folder`` (None: it can). Creates and removes one
    empty file: permissions alone say nothing for root or on a read-only mount."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"cannot write in {folder}: permission denied"
    try:
        fd, tmp = tempfile.mkstemp(prefix=".viscover-probe-", dir=folder)
    except OSError as exc:
        return f"cannot write in {folder}: {exc.strerror or exc}"
    os.close(fd)
    os.unlink(tmp)
    return None


def check_output_file(text, *, suffixes=None) -> Path:
    """The path of a file to write (a new one, or a regular file to replace); raises
    :class:`UsageError` when it cannot be: an empty path, a folder, a device or other
    special file (replacing /dev/null would be a disaster), a missing folder, a file where
    the folder should be, a folder where nothing can be created, an extension not in
    ``suffixes``."""
    s = str(text)
    if not s.strip():
        raise UsageError("empty path")
    p = Path(s)
    if suffixes is not None and p.suffix.lower() not in suffixes:
        raise UsageError(f"{s}: unknown extension {p.suffix or '(none)'!r} "
                         f"(use {', '.join(suffixes)})")
    if p.is_dir():
        raise UsageError(f"{s}: is a folder, not a file")
    if p.exists() and not p.is_file():
        raise UsageError(f"{s}: exists and is not a regular file")
    parent = Path(os.path.abspath(s)).parent
    if not parent.exists():
        for up in parent.parents:  # the first that exists says why
            if up.exists():
                if not up.is_dir():
                    raise UsageError(f"{s}: {up} is not a folder")
                break
        raise UsageError(f"{s}: directory {parent} does not exist")
    if not parent.is_dir():
        raise UsageError(f"{s}: {parent} is not a folder")
    why = _probe_writable(parent)
    if why:
        raise UsageError(f"{s}: {why}")
    return p


def check_output_dir(text, *, parents: bool = True, empty: bool = False) -> Path:
    """A folder to write files into, made if missing (its missing parents too when
    ``parents``); ``empty``: it must not exist or be empty. Raises :class:`UsageError`."""
    s = str(text)
    if not s.strip():
        raise UsageError("empty path")
    p = Path(os.path.abspath(s))
    if p.exists():
        if not p.is_dir():
            raise UsageError(f"{s}: not a folder")
        if empty and any(p.iterdir()):
            raise UsageError(f"{s}: not empty")
        why = _probe_writable(p)
        if why:
            raise UsageError(f"{s}: {why}")
        return Path(s)
    up = p.parent
    if not parents and not up.exists():
        raise UsageError(f"{s}: directory {up} does not exist")
    while not up.exists():
        up = up.parent
    if not up.is_dir():
        raise UsageError(f"{s}: {up} is not a folder")
    why = _probe_writable(up)
    if why:
        raise UsageError(f"{s}: {why}")
    return Path(s)


def check_planned_outputs(folder, names, *, inputs=()) -> list[Path]:
    """The files a command will write into ``folder`` (``names``), checked before anything
    starts: none may be a folder or a special file, nor an input (``inputs``: ``(label,
    path)``). Returns their paths. The folder itself: :func:`check_output_dir`."""
    paths = [Path(folder) / n for n in names]
    for p in paths:
        if p.is_dir():
            raise UsageError(f"{p}: is a folder, not a file (it is one of the outputs)")
        if p.exists() and not p.is_file():
            raise UsageError(f"{p}: exists and is not a regular file (it is one of the "
                             "outputs)")
    check_overlap([(str(p), p) for p in paths], inputs)
    return paths


class OutputFile:
    """A file the command writes (``--out``, ``--record``, ``--plot``): see
    :func:`check_output_file`. ``suffixes``: the extensions that choose a format."""

    kind = "output_file"

    def __init__(self, *, suffixes=None):
        self.suffixes = tuple(suffixes) if suffixes else None

    def __call__(self, text):
        try:
            check_output_file(text, suffixes=self.suffixes)
        except UsageError as exc:
            _fail(str(exc))
        return str(text)

    def paths(self, value) -> list[Path]:
        return [Path(value)]


class OutputDir:
    """A folder the command writes into: see :func:`check_output_dir`."""

    kind = "output_dir"

    def __init__(self, *, parents: bool = True, empty: bool = False):
        self.parents = parents
        self.empty = empty

    def __call__(self, text):
        try:
            check_output_dir(text, parents=self.parents, empty=self.empty)
        except UsageError as exc:
            _fail(str(exc))
        return str(text)

    def paths(self, value) -> list[Path]:
        return [Path(value)]


def _check_input(path: Path, shown: str) -> None:
    if not path.exists():
        raise UsageError(f"{shown}: cannot read: no such file")
    if path.is_dir():
        raise UsageError(f"{shown}: cannot read: is a folder")
    if not path.is_file():
        raise UsageError(f"{shown}: cannot read: not a regular file")
    if not os.access(path, os.R_OK):
        raise UsageError(f"{shown}: cannot read: permission denied")


class InputFile:
    """A file the command reads: it exists, is a regular file and is readable. ``text``:
    it must also be UTF-8 text (its content is checked by the command that reads it)."""

    kind = "input_file"

    def __init__(self, *, text: bool = False, what: str = "file"):
        self.text = text
        self.what = what

    def __call__(self, value):
        s = str(value)
        try:
            if not s.strip():
                raise UsageError("empty path")
            _check_input(Path(s), s)
            if self.text:
                _utf8(Path(s), s)
        except UsageError as exc:
            _fail(str(exc))
        return s

    def paths(self, value) -> list[Path]:
        return [Path(value)]


def _utf8(path: Path, shown: str) -> str:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise UsageError(f"{shown}: cannot read: {exc.strerror or exc}") from None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UsageError(f"{shown}: not UTF-8 text (byte {exc.start})") from None


class ScenarioFile:
    """A scenario: a file, or a shipped scenario's name (``scene_b``), readable JSON (see
    :func:`read_json`). Returns the text as given; the command validates the scenario
    itself (``control.problem``: the geometry, the agents)."""

    kind = "scenario"

    def __call__(self, value):
        from viscover.scenarios import names, resolve

        s = str(value)
        try:
            if not s.strip():
                raise UsageError("empty scenario")
            p = resolve(s)
            if not p.exists():
                raise UsageError(f"{s}: cannot read: no such file, nor a shipped scenario "
                                 f"({', '.join(names())})")
            _check_input(p, s)
            read_json(p)  # not UTF-8, nested too deep, not JSON: named with the option
        except UsageError as exc:
            _fail(str(exc))
        return s

    def paths(self, value) -> list[Path]:
        from viscover.scenarios import resolve

        return [resolve(str(value))]


class Json5File(InputFile):
    """A zenoh config file (JSON5), parsed by zenoh itself: what the daemons would fail
    on is refused here. ``template``: ``${ROLE}``/``${ID}`` are filled in first."""

    kind = "json5"

    def __init__(self, *, template: bool = False):
        super().__init__(text=True, what="zenoh config")
        self.template = template

    def __call__(self, value):
        s = super().__call__(value)
        text = Path(s).read_text(encoding="utf-8")
        if self.template:
            text = text.replace("${ROLE}", "agent").replace("${ID}", "0")
        depth = _max_depth(text, json5=True)
        if depth > MAX_JSON_DEPTH:
            # zenoh's parser recurses without a limit: a deep enough file is a segfault
            _fail(f"{s}: nested {depth} deep (a zenoh config here is at most "
                  f"{MAX_JSON_DEPTH} deep)")
        import zenoh

        try:
            zenoh.Config.from_json5(text)
        except Exception as exc:  # noqa: BLE001 - zenoh.ZError, or a panic's exception
            _fail(f"{s}: not a valid zenoh config (JSON5): {_zenoh_reason(exc)}")
        return s


def _zenoh_reason(exc) -> str:
    """zenoh's message without its source location, the pest caret drawing as one line."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(exc))
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    # pest: " --> 1:1 | 1 | {bad | ^--- | = expected ..."
    where = next((ln[4:] for ln in lines if ln.startswith("-->")), None)
    said = next((ln[2:] for ln in lines if ln.startswith("= ")), None)
    if said:
        return f"{said} at line:column {where}" if where else said
    return one_line(text)[:300]


def read_json(path, *, max_depth: int = MAX_JSON_DEPTH, max_bytes: int = MAX_JSON_BYTES):
    """Parse a JSON file; raises :class:`UsageError` naming the file: cannot read, larger
    than ``max_bytes``, not UTF-8, not JSON, nested deeper than ``max_depth`` (refused
    before anything recurses)."""
    p = Path(path)
    try:
        if p.stat().st_size > max_bytes:
            raise UsageError(f"{path}: too large for a JSON input ({p.stat().st_size} bytes, "
                             f"at most {max_bytes})")
        raw = p.read_bytes()
    except OSError as exc:
        raise UsageError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UsageError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    depth = _max_depth(text)
    if depth > max_depth:
        raise UsageError(f"{path}: nested {depth} deep (a JSON input here is at most "
                         f"{max_depth} deep)")
    try:
        return json.loads(text, object_pairs_hook=_no_duplicate_keys)
    except _DuplicateKey as exc:
        raise UsageError(f"{path}: key {exc.args[0]!r} appears twice in one object (JSON "
                         "would keep the last silently)") from None
    except RecursionError:  # pragma: no cover - the depth check comes first
        raise UsageError(f"{path}: nested too deeply") from None
    except ValueError as exc:
        raise UsageError(f"{path}: not valid JSON: {exc}") from None


class _DuplicateKey(Exception):
    pass


def _no_duplicate_keys(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def _max_depth(text: str, *, json5: bool = False) -> int:
    """The deepest nesting of [ and { outside strings (no recursion, one pass); with
    ``json5``, outside 'single-quoted' strings and // and /* */ comments too."""
    depth = best = 0
    quote = None  # the open string's quote
    esc = False
    i, n = 0, len(text)
    while i < n:
        ch = text[i]
        if quote is not None:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == quote:
                quote = None
        elif ch == '"' or (json5 and ch == "'"):
            quote = ch
        elif json5 and ch == "/" and text.startswith("//", i):
            j = text.find("\n", i)
            i = n if j < 0 else j
            continue
        elif json5 and ch == "/" and text.startswith("/*", i):
            j = text.find("*/", i + 2)
            i = n if j < 0 else j + 2
            continue
        elif ch in "[{":
            depth += 1
            best = max(best, depth)
        elif ch in "]}":
            depth -= 1
        i += 1
    return best


# -- the network and the run -------------------------------------------------------------

#: zenoh's link protocols whose address is HOST:PORT
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_PATH_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
_HOST = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                   r"(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*\.?$")


def _check_host(host: str) -> bool:
    if host.startswith("[") and host.endswith("]"):
        import ipaddress

        try:
            ipaddress.IPv6Address(host[1:-1].split("%")[0])
            return True
        except ValueError:
            return False
    return bool(_HOST.match(host))


class Endpoint:
    """A zenoh endpoint, ``PROTOCOL/ADDRESS[?METADATA][#CONFIG]``: ``tcp/10.0.0.5:7447``,
    ``tls/host:7447``, ``udp/[::1]:7447``, ``unixsock-stream//tmp/zenoh.sock``. For the IP
    protocols ADDRESS is HOST:PORT (PORT 1..65535; 0 too when ``listen``)."""

    kind = "endpoint"

    def __init__(self, *, listen: bool = False):
        self.listen = listen

    def __call__(self, text):
        s = str(text)
        form = "expected PROTOCOL/HOST:PORT, e.g. tcp/127.0.0.1:7447"
        proto, sep, rest = s.partition("/")
        address = re.split(r"[?#]", rest, maxsplit=1)[0]
        if not sep or not proto or not address or any(c.isspace() for c in s):
            _fail(f"{form}, got {s!r}")
        if proto in _PATH_PROTOCOLS:
            return s
        if proto not in _IP_PROTOCOLS:
            _fail(f"unknown protocol {proto!r} in {s!r} (known: "
                  f"{', '.join(_IP_PROTOCOLS + _PATH_PROTOCOLS)})")
        host, colon, port = address.rpartition(":")
        if not colon or not host:
            _fail(f"{form}, got {s!r} (no port)")
        if not _check_host(host):
            _fail(f"{s!r}: {host!r} is not a host name or address")
        low = 0 if self.listen else 1
        if not (port.isdigit() and low <= int(port) <= 65535):
            _fail(f"{s!r}: port must be {low}..65535, got {port!r}")
        return s


class RunId:
    """A run id: it is a chunk of every key expression of the run, so 1-64 of
    ``A-Z a-z 0-9 _ -`` (no ``/``, ``*``, ``$``, ``?``, ``#``, blanks)."""

    kind = "run_id"

    def __call__(self, text):
        from viscover.protocol.keys import valid_run_id

        s = str(text)
        if not valid_run_id(s):
            _fail(f"must be 1-64 characters of A-Z, a-z, 0-9, _ and - (it is part of "
                  f"every key expression of the run), got {s!r}")
        return s


class HostPort:
    """``PORT``, ``HOST:PORT`` or ``[IPv6]:PORT`` (port 0..65535, 0 = any free one);
    returns the text, or ``(host, port)`` when ``as_tuple``."""

    kind = "hostport"

    def __init__(self, *, as_tuple: bool = False, default_host: str = "127.0.0.1"):
        self.as_tuple = as_tuple
        self.default_host = default_host

    def __call__(self, text):
        s = str(text).strip()
        host, sep, port = s.rpartition(":")
        if not sep:
            host, port = self.default_host, s
        host = host.strip("[]") or self.default_host
        if not port.isdigit():
            _fail(f"expected [HOST:]PORT, got {str(text)!r}")
        if not 0 <= int(port) <= 65535:
            _fail(f"port must be 0..65535, got {int(port)}")
        if not (_check_host(host) or _check_host(f"[{host}]")):
            _fail(f"{host!r} is not a host name or address")
        return (host, int(port)) if self.as_tuple else str(text)


class _OptionText:
    """An option's text checked by a parser of ``options`` (named by ``_parser``), then
    returned as given: what the text refers to is for the command to check."""

    kind = ""
    _parser = ""

    def __call__(self, text):
        from . import options

        try:
            getattr(options, self._parser)(str(text))
        except options.OptionError as exc:
            flag = f"--{self.kind}"
            _fail(str(exc).removeprefix(f"{flag}: ").removeprefix(f"{flag} "))
        return str(text)


class SpawnSpec(_OptionText):
    """``TICK:X,Y`` (an agent joining at TICK at (X, Y)); returns the text. Where it may
    stand (inside Q_delta) is for the command to check, with the scenario."""

    kind = "spawn"
    _parser = "parse_spawn"


class RetireSpec(_OptionText):
    """``TICK:ID`` (agent ID leaving at TICK); returns the text. Whether ID is an agent of
    the run is for the command to check, with the scenario and the spawns."""

    kind = "retire"
    _parser = "parse_retire"


# -- after parsing -----------------------------------------------------------------------

def parser_of(parser: argparse.ArgumentParser, args) -> argparse.ArgumentParser:
    """The (sub)parser that parsed the command ``args`` holds (itself without commands)."""
    for act in parser._actions:
        if isinstance(act, argparse._SubParsersAction):
            name = getattr(args, act.dest, None)
            if name in act.choices:
                return parser_of(act.choices[name], args)
    return parser


def _same(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check_paths(parser: argparse.ArgumentParser, args, *, extra_outputs=()) -> None:
    """No output of the parsed command (an ``OutputFile``/``OutputDir`` option, or one
    of ``extra_outputs``: ``(label, path)``) is one of its input files (an ``InputFile``/
    ``ScenarioFile``/``Json5File`` option), nor another output: see :func:`check_overlap`."""
    inputs, outputs = [], []
    for act in parser_of(parser, args)._actions:
        t = act.type
        if not hasattr(t, "paths"):
            continue
        values = getattr(args, act.dest, None)
        if values is None:
            continue
        label = act.option_strings[-1] if act.option_strings else act.dest
        for v in values if isinstance(values, list) else [values]:
            side = outputs if t.kind.startswith("output") else inputs
            side += [(f"{label} {v}", p) for p in t.paths(v)]
    check_overlap(outputs + [(str(a), b) for a, b in extra_outputs], inputs)


def check_overlap(outputs, inputs) -> None:
    """``outputs`` and ``inputs`` are ``(label, path)``; raises :class:`UsageError` when
    an output is an input (the same file: its real path, or a hard link of it) or two
    outputs share a path: "--record s.json: is the input scenario s.json (an input file
    is never overwritten)"."""
    outputs = [(label, Path(p)) for label, p in outputs]
    for k, (label, p) in enumerate(outputs):
        for ilabel, ip in inputs:
            ip = Path(ip)
            if os.path.realpath(p) == os.path.realpath(ip) or (
                    p.exists() and ip.exists() and _same(p, ip)):
                raise UsageError(f"{label}: is the input {ilabel} (an input file is never "
                                 "overwritten)")
        for olabel, op in outputs[:k]:
            if os.path.realpath(p) == os.path.realpath(op):
                raise UsageError(f"{label}: is also {olabel} (two outputs cannot share a "
                                 "path)")


# -- verbosity, the same on every command -------------------------------------------------

_COMMON = [
    (("-q", "--quiet"), dict(action="store_true", dest="quiet",
                             help="no progress bars, log or informational lines (results and errors still print)")),
    (("-v", "--verbose"), dict(action="count", dest="verbose",
                               help="more log lines (-v: INFO, -vv: DEBUG)")),
    (("--log-level",), dict(choices=LOG_LEVELS, dest="log_level",
                            help="logging verbosity (overrides -q/-v; default WARNING)")),
    (("--debug",), dict(action="store_true", dest="debug",
                        help="on an unexpected error, print the traceback")),
]


def add_common_arguments(parser, *, sub: bool = False) -> None:
    """-q/--quiet, -v/--verbose, --log-level and --debug. ``sub``: on a command's parser,
    whose values must not reset those given before the command (``viscover -v run``):
    their defaults are suppressed and :func:`log_level` reads either. An option string
    the parser already has is left to it."""
    taken = set(parser._option_string_actions)
    for flags, kw in _COMMON:
        free = [f for f in flags if f not in taken]
        if not free:
            continue
        kw = dict(kw)
        if sub:
            kw["default"] = argparse.SUPPRESS
        elif kw.get("action") == "count":
            kw["default"] = 0
        parser.add_argument(*free, **kw)


def log_level(args, default: str = "WARNING") -> str:
    """The level the common options ask for: --log-level, else -vv DEBUG, -v INFO,
    -q ERROR, else ``default``."""
    if getattr(args, "log_level", None):
        return args.log_level
    v = getattr(args, "verbose", 0) or 0
    if v >= 2:
        return "DEBUG"
    if v == 1:
        return "INFO"
    if getattr(args, "quiet", False):
        return "ERROR"
    return default


# -- the one error path ------------------------------------------------------------------

def exit_status(exc: SystemExit) -> int:
    """The status a ``SystemExit`` means (``sys.exit("text")`` prints the text: 1)."""
    if exc.code is None:
        return 0
    if isinstance(exc.code, int):
        return exc.code
    print(one_line(exc.code), file=sys.stderr)
    return 1


def guarded(prog: str, body, *, argv=None, user_errors: tuple = ()) -> int:
    """Run ``body()`` (the parsing and the command) as the program's one error path:

    * its return value is the exit status; argparse's exits (an error, ``--help``) pass
      through as theirs;
    * a user error (:class:`UsageError`, ``user_errors``, or an exception whose class says
      ``usage_error = True``, such as an unreachable ``--connect``) is one line,
      ``PROG: error: MESSAGE``, status 2;
    * Ctrl-C (``KeyboardInterrupt``) is ``PROG: interrupted``, status 130;
    * a closed stdout (``viscover cells | head``) is status 0, silently;
    * anything else is ``PROG: internal error: TYPE: MESSAGE (run with --debug for the
      traceback)``, status 1; with ``--debug`` in ``argv`` the traceback comes first.

    ``argv`` None means a program's own entry point: Ctrl-C stays ignored on its way out
    (a second one must not print a traceback from the interpreter's shutdown); with an
    explicit ``argv`` (a caller in this process) the handler is restored.
    """
    own = argv is None
    argv = sys.argv[1:] if own else list(argv)
    debug = "--debug" in argv
    try:
        return int(body() or 0)
    except SystemExit as exc:
        return exit_status(exc)
    except KeyboardInterrupt:
        old = _ignore_sigint()
        try:
            print(f"{prog}: interrupted", file=sys.stderr, flush=True)
        finally:
            if not own and old is not None:
                import signal

                signal.signal(signal.SIGINT, old)
        return 130
    except BrokenPipeError:
        _silence_stdout()
        return 0
    except Exception as exc:  # noqa: BLE001 - this is the one place that catches all
        if debug:
            import traceback

            traceback.print_exc()
        if isinstance(exc, (UsageError, *user_errors)) or getattr(exc, "usage_error", False):
            print(f"{prog}: error: {one_line(exc)}", file=sys.stderr, flush=True)
            return 2
        print(f"{prog}: internal error: {type(exc).__name__}: {one_line(exc)} "
              "(run with --debug for the traceback)", file=sys.stderr, flush=True)
        return 1


def _ignore_sigint():
    """Ignore Ctrl-C from here on (main thread only); returns the handler it replaced."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGINT, signal.SIG_IGN)


def _silence_stdout() -> None:
    """After EPIPE: point stdout at /dev/null so the interpreter's last flush is quiet."""
    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, sys.stdout.fileno())
        os.close(fd)
    except (OSError, ValueError, AttributeError):  # not a real file (a test's capture)
        pass
