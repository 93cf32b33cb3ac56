"""Authenticated codecs: every message of a run carries a tag that its receiver checks.

A run has *principals*: worldsim (``"w"``) and the agents that may exist (``"0"`` ..
``"n-1"``: the scenario's and the ones worldsim may spawn, the run's *roster*). The
launcher makes the run's secrets (:class:`RunSecrets`) and gives each process a key file
with what that process may hold (:meth:`RunSecrets.file_for`); ``agentd --key-file`` and
``worldsim --key-file`` read it (:func:`load_keyring`). Two schemes:

``run`` (one shared run key)
    Every process holds the same 32 random bytes K. Each message carries
    HMAC-SHA256(K, context): an outsider cannot make or change a message, but any holder
    of K can claim to be any principal.

``agent`` (per-agent keys, the default)
    Each principal a holds a *pair key* K(a, b) with every other principal b, derived
    by the launcher as HMAC-SHA256(M, "viscover pair key/1" | run | a | b) from a master
    secret M that only the launcher and worldsim hold, plus its own Ed25519 signing key
    and every principal's public key. A message for one recipient (``state/I``,
    ``cmd/I``, ``pos/J/I``, ``stats/I``, ``disc/I``, a discovery reply) carries
    HMAC-SHA256(K(sender, recipient), context); a message for many (``world``,
    ``tick``, ``density``, discovery queries) an Ed25519 signature. Sound because a pair
    key is known to its two ends only (and to worldsim, which is the physics and can
    move anybody anyway): a receiver that did not write a message itself knows the other
    end did; a signature is checked with the public key of the principal it names.
    An agent holding its own keys can speak only as itself.

The tag binds the *context*: the scheme, the zenoh key the message travels on (which
names the run, the kind and the addresses: ``pos/J/I`` is I's position for J only), the
principal who wrote it, the recipient, and the body. So a tag is valid on one key of one
run only; and the body holds the tick, so an old message replayed is a message of an
old tick, which receivers drop (``agentd.core``, ``worldsim.core``).

Wire format: the body's JSON with one more member at its end, ``"auth"``::

    {...body...,"auth":"<scheme><principal>:<tag, base64url>"}

scheme ``r`` (run key HMAC), ``p`` (pair key HMAC) or ``s`` (Ed25519), e.g.
``"p3:Qm9v..."``. The receiver cuts the member off, checks the tag over the body's
bytes exactly as they came, then parses that body strictly: what is checked is what is
read. A sealed payload stays JSON (a plain ``json.loads`` reads it, with an extra key).

Failures raise :class:`AuthError` (a :class:`protocol.messages.DecodeError`, which the
cores already drop and count) and are counted in :attr:`AuthCodec.rejected`.

Key material never leaves the key file and the process: :class:`Keyring` and
:class:`RunSecrets` print as ``<redacted>``; recordings hold bodies (``open``), no tags
and no keys.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import json
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path

from . import messages as m
from .codec import Codec
from .keys import RunKeys

__all__ = ["AuthCodec", "AuthError", "Keyring", "RunSecrets", "KeyFileError", "load_keyring",
           "WORLD", "SCHEMES", "MAX_SEALED", "MAX_SEALED_VIEW", "strip", "keyring_from_dict", "add_auth_arguments",
           "codec_from_args"]

WORLD = "w"
#: "agent": pair keys + Ed25519 (an agent speaks only for itself); "run": one shared key.
SCHEMES = ("agent", "run")
_FORMAT = "viscover-keys/1"
_MARK = b',"auth":"'
#: Sealed payloads larger than this are refused before anything else is done.
MAX_SEALED = m.MAX_PAYLOAD + 256
#: ... except a view (lu's second exchange), which may carry a large visibility polygon.
MAX_SEALED_VIEW = m.VIEW_PAYLOAD + 256
#: Keyed HMAC states an AuthCodec keeps (~1 KB each; a run's agent uses a handful, the
#: recorder one per pair that talks).
MAC_CACHE = 16384
_DOMAIN = b"viscover auth/1\0"


class AuthError(m.DecodeError):
    """A payload whose tag is missing, malformed, or does not verify."""


class KeyFileError(ValueError):
    """A key file that cannot be read or does not fit the run or the process."""


def _b64(raw: bytes) -> bytes:
    return base64.urlsafe_b64encode(raw).rstrip(b"=")


def _unb64(text: bytes) -> bytes:
    return base64.urlsafe_b64decode(text + b"=" * (-len(text) % 4))


def strip(payload: bytes) -> bytes:
    """The body of a sealed payload, **without checking its tag** (for viewers that trust
    their router); a plain payload is returned as it is."""
    i = payload.rfind(_MARK)
    if i < 0 or not payload.endswith(b'"}'):
        return payload
    return payload[:i] + b"}"


def _pair_key(master: bytes, run: str, a: str, b: str) -> bytes:
    lo, hi = sorted((a, b))
    return hmac.digest(master, b"viscover pair key/1\0" + run.encode() + b"\0" +
                       lo.encode() + b"\0" + hi.encode(), "sha256")


def _principal(who) -> str:
    return WORLD if who in (WORLD, None) else str(int(who))


def _ed25519():
    """PyNaCl's Ed25519 (libsodium): 1.4 MB of RSS per process, where pyca/cryptography's
    took 8.5 MB, and half its CPU per signature check (measured here)."""
    import nacl.signing

    return nacl.signing


@dataclass
class Keyring:
    """What one process holds. ``me``: its principal (``"w"``, an agent id as a string,
    or ``"o"`` for an observer that only verifies). Prints as ``<redacted>``."""

    scheme: str
    run: str
    me: str
    ids: int                                   # the roster: agents 0..ids-1 may exist
    run_key: bytes | None = None               # scheme "run"
    master: bytes | None = None                # scheme "agent": worldsim and the launcher
    pair: dict[str, bytes] = field(default_factory=dict)
    signing: object | None = None              # nacl.signing.SigningKey
    public: dict[str, object] = field(default_factory=dict)  # principal -> VerifyKey
    #: derives K(me, b) on first use instead of a table (RunSecrets.keyring, in-process)
    derive: object | None = field(default=None, repr=False)

    def __repr__(self) -> str:
        return f"Keyring(scheme={self.scheme!r}, run={self.run!r}, me={self.me!r}, " \
               f"ids={self.ids}, <redacted>)"

    __str__ = __repr__

    def pair_key(self, a: str, b: str) -> bytes | None:
        """K(a, b), if this process may hold it."""
        if self.master is not None:
            k = self.pair.get(f"{a}\0{b}")
            if k is None:
                k = _pair_key(self.master, self.run, a, b)
                self.pair[f"{a}\0{b}"] = self.pair[f"{b}\0{a}"] = k
            return k
        if b == self.me:
            a, b = b, a
        if a != self.me:
            return None
        k = self.pair.get(b)
        if k is None and self.derive is not None and b != a and self.known(b):
            k = self.pair[b] = self.derive(b)
        return k

    def known(self, principal: str) -> bool:
        if principal == WORLD:
            return True
        return principal.isdigit() and int(principal) < self.ids


class RunSecrets:
    """A run's secrets, made by the launcher (or ``viscover keys``) and never written
    anywhere but the key files. Prints as ``<redacted>``."""

    def __init__(self, run: str, ids: int, *, scheme: str = "agent"):
        if scheme not in SCHEMES:
            raise ValueError(f"key scheme must be one of {SCHEMES}, got {scheme!r}")
        if ids < 0:
            raise ValueError(f"the roster must be >= 0 agents, got {ids}")
        RunKeys(run)  # a valid run id
        self.run, self.ids, self.scheme = run, int(ids), scheme
        self._secret = secrets.token_bytes(32)
        self._seeds: dict[str, bytes] = {}
        if scheme == "agent":
            self._seeds = {p: secrets.token_bytes(32) for p in self.principals()}

    def __repr__(self) -> str:
        return f"RunSecrets(run={self.run!r}, ids={self.ids}, scheme={self.scheme!r}, <redacted>)"

    def principals(self) -> list[str]:
        return [WORLD] + [str(i) for i in range(self.ids)]

    def _public_hex(self) -> dict[str, str]:
        ed = _ed25519()
        if not hasattr(self, "_pub"):
            self._pub = {p: ed.SigningKey(s).verify_key.encode().hex()
                         for p, s in self._seeds.items()}
        return self._pub

    def file_for(self, who) -> dict:
        """The key file of one process: ``who`` is an agent id, ``"w"`` (worldsim; it gets
        the master, to check every message it records) or ``"o"`` (an observer: the master
        and the public keys, no signing key)."""
        me = "o" if who == "o" else _principal(who)
        doc = {"format": _FORMAT, "run": self.run, "scheme": self.scheme, "self": me,
               "ids": self.ids}
        if self.scheme == "run":
            doc["run_key"] = self._secret.hex()
            return doc
        doc["public"] = self._public_hex()
        if me in (WORLD, "o"):
            doc["master"] = self._secret.hex()
        else:
            doc["pair"] = {p: _pair_key(self._secret, self.run, me, p).hex()
                           for p in self.principals() if p != me}
        if me != "o":
            doc["signing"] = self._seeds[me].hex()
        return doc

    def write(self, who, path) -> Path:
        """Write ``who``'s key file, readable by its owner only (mode 0600)."""
        path = Path(path)
        data = json.dumps(self.file_for(who)).encode()
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, data)
        finally:
            os.close(fd)
        return path

    def keyring(self, who) -> Keyring:
        """``who``'s keyring without a file (the in-memory transport, tests): what its key
        file holds, with the pair keys derived on first use (a swarm of 1,024 in one
        process would otherwise derive a million of them up front)."""
        me = "o" if who == "o" else _principal(who)
        ring = Keyring(scheme=self.scheme, run=self.run, me=me, ids=self.ids)
        if self.scheme == "run":
            ring.run_key = self._secret
            return ring
        ed = _ed25519()
        if not hasattr(self, "_pubkeys"):
            self._pubkeys = {p: ed.VerifyKey(bytes.fromhex(h))
                             for p, h in self._public_hex().items()}
        ring.public = self._pubkeys
        if me in (WORLD, "o"):
            ring.master = self._secret
        else:
            secret, run = self._secret, self.run
            ring.derive = lambda b: _pair_key(secret, run, me, b)
        if me != "o":
            ring.signing = ed.SigningKey(self._seeds[me])
        return ring


def keyring_from_dict(doc: dict, *, run: str | None = None, me=None) -> Keyring:
    """A keyring from a key file's contents; ``run``/``me``: what it must be for."""
    try:
        if doc.get("format") != _FORMAT:
            fmt = doc.get("format")
            raise KeyFileError("not a viscover key file (" + ("no \"format\" field" if fmt is None
                                                               else f"format {fmt!r}") + ")")
        scheme, krun, kme, ids = doc["scheme"], doc["run"], doc["self"], int(doc["ids"])
        if scheme not in SCHEMES:
            raise KeyFileError(f"unknown key scheme {scheme!r}")
        if run is not None and krun != run:
            raise KeyFileError(f"the key file is for run {krun!r}, not {run!r}")
        if me is not None and kme != ("o" if me == "o" else _principal(me)):
            raise KeyFileError(f"the key file is for {kme!r}, not {_principal(me)!r}")
        ring = Keyring(scheme=scheme, run=krun, me=kme, ids=ids)
        if scheme == "run":
            ring.run_key = bytes.fromhex(doc["run_key"])
            return ring
        ed = _ed25519()
        ring.public = {p: ed.VerifyKey(bytes.fromhex(h)) for p, h in doc["public"].items()}
        if "master" in doc:
            ring.master = bytes.fromhex(doc["master"])
        ring.pair = {p: bytes.fromhex(h) for p, h in doc.get("pair", {}).items()}
        if "signing" in doc:
            ring.signing = ed.SigningKey(bytes.fromhex(doc["signing"]))
        if ring.master is None and kme != "o" and len(ring.pair) < ids:
            raise KeyFileError("the key file lacks pair keys")
        return ring
    except KeyFileError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        # never echo the content: it is key material
        raise KeyFileError(f"malformed key file ({type(exc).__name__})") from None


def load_keyring(path, *, run: str | None = None, me=None) -> Keyring:
    """Read a key file (``--key-file``); raises :class:`KeyFileError` with a one-line
    reason that names no key material."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the key file: {exc.strerror or exc}") from None
    try:
        doc = json.loads(text)
    except ValueError:
        raise KeyFileError(f"{path}: not JSON") from None
    except RecursionError:  # json recurses per level: a key file is 3 deep
        raise KeyFileError(f"{path}: not a viscover key file (nested too deeply)") from None
    if not isinstance(doc, dict):
        raise KeyFileError(f"{path}: not a viscover key file")
    try:
        return keyring_from_dict(doc, run=run, me=me)
    except KeyFileError as exc:
        raise KeyFileError(f"{path}: {exc}") from None


class AuthCodec(Codec):
    """A :class:`protocol.codec.Codec` that seals with the tag of ``keyring``'s scheme
    and opens only payloads whose tag verifies (see the module docstring).

    Not thread-safe: one instance per thread (the recorder has its own)."""

    authenticated = True

    def __init__(self, keyring: Keyring):
        self.ring = keyring
        self.keys = RunKeys(keyring.run)
        self._pre = self.keys.prefix + "/"
        self._disc = self.keys.discovery()
        self._me = keyring.me.encode()
        self._routes: dict[str, tuple] = {}
        self._macs: dict[bytes, object] = {}
        #: payloads refused because of their tag (missing, malformed, wrong)
        self.rejected = 0
        #: messages sealed and opened (for the benchmark's per-message costs)
        self.sealed = 0
        self.opened = 0

    @property
    def proves_sender(self) -> bool:
        """True when a verified tag proves who wrote it (per-agent keys)."""
        return self.ring.scheme == "agent"

    def __repr__(self) -> str:
        return f"AuthCodec({self.ring!r})"

    # -- who writes and reads what ---------------------------------------------------
    def _route(self, key: str):
        """(author, recipient) a key implies: author None if the body names it
        (discovery), recipient None if it goes to many. Cached for the run's own keys
        (bounded by the roster), never for others."""
        hit = self._routes.get(key)
        if hit is not None:
            return hit
        route = self._parse_route(key)
        if route[0] is not None and all(p is None or self.ring.known(p) for p in route):
            self._routes[key] = route
        return route

    def _is_view(self, key: str) -> bool:
        return key.startswith(self._pre + "view/")

    def _parse_route(self, key: str):
        if not key.startswith(self._pre):
            return None, None
        parts = key[len(self._pre):].split("/")
        kind = parts[0]
        if kind == "state" and len(parts) == 2:
            return WORLD, parts[1]
        if kind in ("cmd", "stats", "disc") and len(parts) == 2:
            return parts[1], WORLD
        if kind in ("pos", "frontier", "view") and len(parts) == 3:
            return parts[2], parts[1]
        if kind in ("world", "tick", "density") and len(parts) == 1:
            return WORLD, None
        return None, None

    def _mac(self, secret: bytes, message: bytes, *, keep: bool = True) -> bytes:
        """HMAC-SHA256 of ``message`` under ``secret``, from a keyed state made once per
        key and copied per message (``keep`` False: a new key's state is not cached).

        ``hmac.digest`` looks the algorithm up in OpenSSL 3's provider store on every
        call; in a running agent (other libraries' calls in between) that cost a median
        of 25-70 us and a mean of ~100 us a message, against 5 us for a copy of a state
        keyed once (measured in a 16-agent in-memory run: 20,421 tags). The keys are the
        run key or the pair keys of tags that verified (see :meth:`_verifies`), at most
        ``MAC_CACHE`` of them.
        """
        state = self._macs.get(secret)
        if state is None:
            state = hmac.new(secret, digestmod=hashlib.sha256)
            if keep:
                if len(self._macs) >= MAC_CACHE:
                    self._macs.clear()  # a bound, not a policy: a run's pairs fit many times
                self._macs[secret] = state
        h = state.copy()
        h.update(message)
        return h.digest()

    def _verifies(self, secret: bytes, message: bytes, text: bytes) -> bool:
        """Whether ``text`` is the base64 tag of ``message`` under ``secret``. A key's
        state is cached only once a tag verified under it: forged tags on made-up
        pairs must not grow the cache."""
        ok = hmac.compare_digest(text, _b64(self._mac(secret, message, keep=False)))
        if ok and secret not in self._macs:
            self._mac(secret, b"")  # keeps its state
        return ok

    def _context(self, scheme: bytes, key: str, author: bytes, to: bytes, body: bytes) -> bytes:
        return b"".join((_DOMAIN, scheme, b"\0", key.encode(), b"\0", author, b"\0", to, b"\0",
                         body))

    # -- sealing ----------------------------------------------------------------------
    def seal(self, body: bytes, *, key: str, to=None) -> bytes:
        if not body.endswith(b"}"):
            raise ValueError("only JSON objects can be sealed")
        ring = self.ring
        me = ring.me
        _, recipient = self._route(key)
        if to is not None:
            recipient = _principal(to)
        if ring.scheme == "run":
            scheme, rec = b"r", b"*"
            tag = self._mac(ring.run_key, self._context(scheme, key, self._me, rec, body))
        else:
            k = ring.pair_key(me, recipient) if recipient is not None else None
            if k is not None:
                scheme = b"p"
                tag = self._mac(k, self._context(scheme, key, self._me, recipient.encode(), body))
            else:
                if ring.signing is None:
                    raise ValueError(f"{me!r} holds no signing key")
                scheme = b"s"
                tag = ring.signing.sign(self._context(scheme, key, self._me, b"*", body)).signature
        self.sealed += 1
        return b"".join((body[:-1], _MARK, scheme, self._me, b":", _b64(tag), b'"}'))

    def encode(self, msg, *, key: str, to=None) -> bytes:
        return self.seal(self.body(msg), key=key, to=to)

    # -- opening ----------------------------------------------------------------------
    def _fail(self, why: str):
        self.rejected += 1
        return AuthError(why)

    def open(self, payload: bytes, *, key: str) -> tuple[bytes, str]:
        """(body, author) of a payload received on ``key`` whose tag verifies; raises
        :class:`AuthError` otherwise. Does not parse the body."""
        limit = MAX_SEALED_VIEW if self._is_view(key) else MAX_SEALED
        if len(payload) > limit:
            raise self._fail(f"payload of {len(payload)} bytes exceeds {limit}")
        i = payload.rfind(_MARK)
        if i < 0 or not payload.endswith(b'"}'):
            raise self._fail("no authentication tag")
        body = payload[:i] + b"}"
        tagstr = payload[i + len(_MARK):-2]
        colon = tagstr.find(b":")
        if colon < 2:
            raise self._fail("malformed tag")
        scheme, author = tagstr[:1], tagstr[1:colon].decode("ascii", "replace")
        text = tagstr[colon + 1:]
        # MACs are compared as their base64 text: base64 decoding ignores stray characters
        # and the unused low bits of the last one, and only the canonical text of a tag is
        # one (so that a copy of a message is a byte-for-byte copy)
        ring = self.ring
        if not ring.known(author):
            raise self._fail(f"tag of an unknown principal {author!r}")
        want, recipient = self._route(key)
        if key != self._disc and want is None:
            raise self._fail(f"no message is authenticated on {key}")
        if want is not None and author != want:
            raise self._fail(f"{author!r} may not write on {key}")
        a = author.encode()
        if ring.scheme == "run":
            ok = scheme == b"r" and self._verifies(
                ring.run_key, self._context(b"r", key, a, b"*", body), text)
        elif scheme == b"p":
            if recipient is None:  # a discovery reply: for the querier, us
                recipient = ring.me
            k = ring.pair_key(author, recipient) if ring.known(recipient) else None
            ok = k is not None and self._verifies(
                k, self._context(b"p", key, a, recipient.encode(), body), text)
        elif scheme == b"s":
            pub = ring.public.get(author)
            ok = False
            try:
                tag = _unb64(text)
            except (binascii.Error, ValueError):
                tag = b""
            if pub is not None and len(tag) == 64 and _b64(tag) == text:
                from nacl.exceptions import BadSignatureError

                try:
                    pub.verify(self._context(b"s", key, a, b"*", body), tag)
                    ok = True
                except BadSignatureError:
                    ok = False
        else:
            ok = False
        if not ok:
            raise self._fail("tag does not verify")
        self.opened += 1
        return body, author

    def decode(self, payload: bytes, model, *, key: str):
        body, author = self.open(payload, key=key)
        msg = m.decode(body, model)
        # who the body says wrote it must be who the tag proves wrote it
        sender = getattr(msg, "sender", None)
        if sender is not None:
            if author != str(sender):
                raise self._fail(f"message of {sender} tagged by {author!r}")
        elif author != WORLD:
            raise self._fail(f"a {type(msg).__name__} tagged by {author!r}")
        return msg


# -- the daemons' command line ---------------------------------------------------------
def add_auth_arguments(ap, *, key_file=None) -> None:
    """``--key-file`` and ``--insecure``, shared by agentd and worldsim. The key itself is
    never an argument: /proc/PID/cmdline is readable by every user of the host.
    ``key_file``: the argparse type that checks the file's path."""
    ap.add_argument("--key-file", metavar="FILE", type=key_file,
                    help="this process's key file (made by the launcher or `viscover keys`; "
                         "in compose a secret): every message is tagged with it and only "
                         "messages with a valid tag are used")
    ap.add_argument("--insecure", action="store_true",
                    help="no authentication: plain messages, anyone on the router can write "
                         "them (for comparison)")


def codec_from_args(args, *, run: str, me, roster: int | None = None):
    """The codec the daemon's arguments ask for; raises KeyFileError (one line, no key
    material) when they do not fit: neither or both of --key-file/--insecure, a file of
    another run or process, or a roster that differs from ``roster``."""
    from .codec import PLAIN

    if args.insecure:
        if args.key_file:
            raise KeyFileError("--key-file and --insecure: choose one")
        return PLAIN
    if not args.key_file:
        raise KeyFileError("--key-file FILE is required (messages are authenticated; "
                           "--insecure runs without)")
    ring = load_keyring(args.key_file, run=run, me=me)
    if roster is not None and ring.ids != roster:
        raise KeyFileError(f"{args.key_file}: the key file is for {ring.ids} agents, the run "
                           f"has {roster} (the scenario's and the --spawn list)")
    return AuthCodec(ring)
