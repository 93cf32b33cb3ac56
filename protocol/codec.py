"""Turning wire messages into bytes and back, for the cores.

The cores (``agentd.core``, ``worldsim.core``) never call ``encode``/``decode`` directly:
they hold a :class:`Codec`, so that what goes on the bus (plain JSON, or JSON with an
authentication tag) is decided in one place. ``decode`` gets the key the bytes came on:
a codec may bind a message to its key (a tag over key and payload), and it knows whose
key a message must be signed with from the key's sender.

This module imports only pydantic (through ``protocol.messages``).
"""

from __future__ import annotations

from . import messages as m

__all__ = ["Codec", "PLAIN"]

#: The key under which ``Codec.open`` reports who wrote a plain payload: nobody proves it.
UNPROVEN = None


class Codec:
    """Plain JSON, validated on receipt (``protocol.messages``).

    ``encode(msg, key=k)`` is ``seal(body(msg), key=k)``: a message that goes to several
    keys (an agent's position to each of its contacts) is serialised once and sealed per
    key. Discovery payloads travel to several tiles at once; they are sealed and opened
    with the run's discovery key (``RunKeys.discovery()``), and a reply names its one
    recipient, the querier, with ``to``.

    The authenticating codec is ``protocol.auth.AuthCodec``."""

    #: True when every payload must carry a valid tag (``protocol.auth``).
    authenticated = False
    #: True when a valid tag proves which principal wrote the message (per-agent keys).
    proves_sender = False
    #: Payloads refused for their tag (always 0 here).
    rejected = 0

    def body(self, msg) -> bytes:
        """The message's JSON (the same for every key)."""
        return m.encode(msg)

    def seal(self, body: bytes, *, key: str, to=None) -> bytes:
        """The bytes that go out on ``key`` for this body (``to``: the one recipient, an
        agent id, where the key does not name it)."""
        return body

    def encode(self, msg, *, key: str, to=None) -> bytes:
        """The bytes of ``msg`` as they go out on ``key``."""
        return self.seal(self.body(msg), key=key, to=to)

    def open(self, payload: bytes, *, key: str) -> tuple[bytes, str | None]:
        """(body, who wrote it) of a payload received on ``key``, without parsing the
        body; the plain codec proves nobody (``None``)."""
        return payload, UNPROVEN

    def decode(self, payload: bytes, model, *, key: str):
        """The message of ``model`` in ``payload`` received on ``key``; raises
        :class:`protocol.messages.DecodeError` for anything that is not one."""
        return m.decode(payload, model)


#: The plain codec (no authentication).
PLAIN = Codec()
