"""Message decoding of MCAP channels, and field paths into decoded messages.

JSON messages (mfdiag's own and most foreign JSON logs) are decoded on the replay's hot path
by the assembler itself; this module gives everything else a decoder per channel: ROS 2
CDR messages with a ``ros2msg`` schema (mfdiag's own CDR logs among them), by the numpy
decoder of :mod:`mfdiag.logs.cdr`, or for a schema it does not read through the
maintained ``mcap-ros2-support`` decoder (docs/files.md, "Logs from ROS 2"). A field path
``state.y[2]`` reads JSON objects and arrays and decoded ROS 2 messages alike.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["ENCODINGS", "Decoders", "column_getter", "getter"]

#: the message encodings a replay reads, and their schema encodings
ENCODINGS = {"json": "any (or none)", "cdr": "ros2msg (ROS 2)"}

Decode = Callable[[bytes], Any]


class Decoders:
    """The schemas of a log as they are read, and a decoder for each channel.

    ``for_channel`` returns None for JSON (the assembler's own fast path), a function
    ``bytes -> message`` for ROS 2 CDR, and raises ValueError naming the channel for an
    encoding it cannot read.
    """

    def __init__(self) -> None:
        self.schemas: dict[int, Any] = {}
        self._factory: Any = None
        self._compiled: dict[int, Any] = {}  # schema id: numpy decoder, or False (none)

    def schema(self, record: Any) -> None:
        self.schemas[record.id] = record

    def for_channel(self, channel: Any) -> Decode | None:
        encoding = channel.message_encoding
        if encoding in ("json", ""):
            return None
        if encoding == "cdr":
            schema = self.schemas.get(channel.schema_id)
            if schema is None or schema.encoding != "ros2msg":
                raise ValueError(
                    f"channel {channel.topic!r}: CDR messages need a ros2msg schema, got "
                    f"{getattr(schema, 'encoding', 'none')!r}"
                )
            fast = self._compiled.get(schema.id)
            if fast is None:
                from mfdiag.logs.cdr import compile_decoder

                try:
                    fast = compile_decoder(schema.name, schema.data.decode())
                except Exception as exc:  # the ROS parser's own errors: a bad schema
                    raise ValueError(
                        f"channel {channel.topic!r}: its ros2msg schema {schema.name!r} "
                        f"cannot be read ({exc})"
                    ) from None
                self._compiled[schema.id] = fast or False
            if fast:
                return fast
            if self._factory is None:
                from mcap_ros2.decoder import DecoderFactory

                self._factory = DecoderFactory()
            decoder = self._factory.decoder_for(encoding, schema)
            if decoder is None:
                raise ValueError(f"channel {channel.topic!r}: cannot decode its ros2msg schema")
            return decoder
        known = ", ".join(f"{k} ({v})" for k, v in ENCODINGS.items())
        raise ValueError(
            f"channel {channel.topic!r}: message encoding {encoding!r} is not read; known: {known}"
        )


def _keys(path: str) -> list[str | int]:
    """The steps of a field path ``a.b[2].c``: names and indexes, in order."""
    keys: list[str | int] = []
    for part in path.split("."):
        name, _, rest = part.partition("[")
        if name:
            keys.append(name)
        while rest:
            idx, _, rest = rest.partition("]")
            keys.append(int(idx))
            rest = rest.lstrip("[")
    return keys


def getter(path: str) -> Callable[[Any], Any]:
    """A function reading ``a.b[2].c`` from a decoded message: JSON objects (and the dicts
    of :mod:`mfdiag.logs.cdr`) by key, arrays by index, decoded ROS 2 messages by attribute.
    A missing field raises KeyError, IndexError, TypeError or AttributeError."""
    keys = _keys(path)

    def step(m: Any, key: str | int) -> Any:
        if isinstance(key, int) or isinstance(m, dict):
            return m[key]
        return getattr(m, key)

    if len(keys) == 1:
        key = keys[0]
        return lambda m: m[key] if isinstance(m, dict) else step(m, key)

    def get(m: Any) -> Any:
        for key in keys:
            m = step(m, key)
        # an element of a CDR array (numpy): the Python number JSON would give
        return m.item() if isinstance(m, np.generic) else m

    return get


def column_getter(path: str) -> Callable[[Any], Any]:
    """:func:`getter` of a message of columns (:meth:`mfdiag.logs.cdr.Decoder.columns`):
    the field's values in every message, an index reading an array's element in each.
    A missing field raises KeyError, IndexError or TypeError."""
    keys = _keys(path)

    def get(m: Any) -> Any:
        for key in keys:
            if isinstance(key, int):
                if not isinstance(m, np.ndarray) or m.ndim != 2:
                    raise TypeError(f"no element {key} of a value that is not an array")
                m = m[:, key]
            else:
                m = m[key]
        return m

    return get
