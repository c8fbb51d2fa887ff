"""ROS 2 CDR messages with numpy: a decoder compiled from a ``ros2msg`` schema, and the
encoder of mfdiag's own CDR logs (docs/files.md, "Logs from ROS 2" and "MCAP layout").

CDR is OMG's Common Data Representation (XCDR1, as ROS 2's default RMWs write it): a
4-byte encapsulation header whose second byte is odd for little-endian, then the fields in
order, each primitive aligned to its own size (at most 8) counted from the end of the
header; a sequence (``T[]``, ``T[<=N]``) and a string are a uint32 length first (a string's
counts its NUL), a fixed array (``T[N]``) is its elements alone. ``mcap-ros2-support``
decodes an array element by element; here an array of numbers is one ``np.frombuffer``,
which is what makes a fleet topic of 1,000 agents' floats cheap to read. The values are
those ``mcap-ros2-support`` decodes (a test compares them on every primitive type): nested
messages are dicts, arrays of numbers and flags numpy arrays, strings ``str``. Messages of
one layout (one length, and each sequence and string of one length: a topic's run in a
chunk, most often) decode at once into columns, each field's values in every message
(:meth:`Decoder.columns`, the reader's steps of a chunk at once).

A schema with a type this decoder does not read (``wstring``, ROS 1's ``time``) makes
:func:`compile_decoder` return None: the caller falls back to ``mcap-ros2-support``. A
message in another encapsulation than plain CDR (XCDR2, a parameter list) is an error, where
``mcap-ros2-support`` reads it as plain CDR.
"""

from __future__ import annotations

import contextlib
import io
import re
import struct
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["Decoder", "Encapsulation", "Encoder", "compile_decoder"]

#: primitive type -> (numpy dtype code without byte order, size in bytes)
PRIMITIVES = {
    "bool": ("u1", 1),
    "byte": ("u1", 1),
    "char": ("i1", 1),
    "int8": ("i1", 1),
    "uint8": ("u1", 1),
    "int16": ("i2", 2),
    "uint16": ("u2", 2),
    "int32": ("i4", 4),
    "uint32": ("u4", 4),
    "int64": ("i8", 8),
    "uint64": ("u8", 8),
    "float32": ("f4", 4),
    "float64": ("f8", 8),
}
_STRUCT = {"u1": "B", "i1": "b", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "i8": "q",
           "u8": "Q", "f4": "f", "f8": "d"}  # fmt: skip
#: as mcap-ros2-support, these two are known without their definition in the schema
_BUILTIN = {"builtin_interfaces/Time": (("uint32", "sec"), ("uint32", "nanosec")),
            "builtin_interfaces/Duration": (("uint32", "sec"), ("uint32", "nanosec"))}  # fmt: skip

#: encapsulation identifiers other than plain CDR (0x0000 big-, 0x0001 little-endian), by
#: the RTPS encapsulation identifiers of OMG DDS-XTypes 1.3, 7.6.2.1.2: their layouts
#: differ from plain CDR's (XCDR2 aligns 8-byte values to 4), so they are refused rather
#: than read wrong
_KINDS = {2: "PL_CDR_BE", 3: "PL_CDR_LE", 6: "CDR2_BE (XCDR2)", 7: "CDR2_LE (XCDR2)",
          8: "D_CDR2_BE (XCDR2)", 9: "D_CDR2_LE (XCDR2)", 10: "PL_CDR2_BE (XCDR2)",
          11: "PL_CDR2_LE (XCDR2)"}  # fmt: skip

#: reads a value at an offset of the message: (value, next offset)
Read = Callable[[bytes, int], tuple[Any, int]]
#: where a value lies at an offset of the message: (its layout, next offset); the byte
#: ranges (start, size) that fix the layout, a sequence's or a string's length, are added
#: to the list. A number's layout is (offset, dtype, None, flag), an array's (offset,
#: dtype, count, flag), a string's None, a message's a dict of its fields'.
Lay = Callable[[bytes, int, list[tuple[int, int]]], tuple[Any, int]]
Field = tuple[Read, Lay]


class Unsupported(Exception):
    """A schema with a type this decoder does not read."""


class Encapsulation(ValueError):
    """A message in an encapsulation this decoder does not read (not plain CDR)."""


def _msgdefs(name: str, text: str) -> dict[str, Any]:
    """The message definitions of a concatenated ros2msg schema by full and short name, as
    ``mcap-ros2-support`` splits it (``===`` lines, ``MSG: pkg/Name``), parsed by the ROS
    parser it vendors."""
    from mcap_ros2._vendor.rosidl_adapter.parser import parse_message_string

    defs: dict[str, Any] = {}
    text = "\n".join(s for s in text.splitlines() if s.strip())
    for part in re.split(r"^={3,}$", text, flags=re.MULTILINE):
        part = part.strip()
        match = re.match(r"^MSG:\s+(\S+)$", part, flags=re.MULTILINE)
        if match:
            name = match.group(1)
            part = re.sub(r"^MSG:\s+(\S+)$", "", part, flags=re.MULTILINE)
        pkg, msg = name.split("/")[0], name.split("/")[-1]
        with contextlib.redirect_stderr(io.StringIO()):  # it prints its errors, then raises
            defs[name] = defs[f"{pkg}/{msg}"] = parse_message_string(pkg, msg, part)
    return defs


def _align(off: int, size: int) -> int:
    return off + (-(off - 4) % size)


def _prim(kind: str, le: bool, array: int | None) -> Field:
    """A primitive, or an array of them: ``array`` None (one), -1 (a sequence), N (fixed)."""
    code, size = PRIMITIVES[kind]
    order = "<" if le else ">"
    dtype = np.dtype(order + code)
    flag = kind == "bool"
    if array is None:
        unpack = struct.Struct(order + _STRUCT[code]).unpack_from

        def one(b: bytes, off: int) -> tuple[Any, int]:
            off = _align(off, size) if size > 1 else off
            v = unpack(b, off)[0]
            return (v != 0 if flag else v), off + size

        def lay_one(b: bytes, off: int, fixed: list[tuple[int, int]]) -> tuple[Any, int]:
            off = _align(off, size) if size > 1 else off
            if off + size > len(b):
                raise ValueError("a number runs past the message's end")
            return (off, dtype, None, flag), off + size

        return one, lay_one
    native = dtype.newbyteorder("=")
    swap = not dtype.isnative
    count = _prim("uint32", le, None)[0]  # a sequence's length

    def at(b: bytes, off: int, fixed: list[tuple[int, int]] | None) -> tuple[int, int]:
        """The array's length and the offset of its first element."""
        n = array
        if n < 0:
            if fixed is not None:
                fixed.append((_align(off, 4), 4))
            n, off = count(b, off)
        if n and size > 1:
            off = _align(off, size)
        return n, off

    def many(b: bytes, off: int) -> tuple[Any, int]:
        n, off = at(b, off, None)
        v = np.frombuffer(b, dtype, n, off)
        off += n * size
        if flag:
            return v != 0, off
        return (v.astype(native) if swap else v), off

    def lay_many(b: bytes, off: int, fixed: list[tuple[int, int]]) -> tuple[Any, int]:
        n, off = at(b, off, fixed)
        if off + n * size > len(b):
            raise ValueError("an array runs past the message's end")
        return (off, dtype, n, flag), off + n * size

    return many, lay_many


def _string(le: bool) -> Field:
    count = _prim("uint32", le, None)[0]  # its length, the NUL counted

    def read(b: bytes, off: int) -> tuple[str, int]:
        n, off = count(b, off)
        if n > len(b) - off:
            raise ValueError(f"a string of {n} bytes runs past the message's end")
        # NUL-terminated; writers differ on whether an empty one is length 0 or 1
        return (b[off : off + n - 1].decode() if n > 1 else ""), off + n

    def lay(b: bytes, off: int, fixed: list[tuple[int, int]]) -> tuple[Any, int]:
        fixed.append((_align(off, 4), 4))
        _, off = read(b, off)
        return None, off

    return read, lay


def _repeat(item: Read, array: int, le: bool) -> Field:
    count = _prim("uint32", le, None)[0]  # a sequence's length

    def read(b: bytes, off: int) -> tuple[list[Any], int]:
        n = array
        if n < 0:
            n, off = count(b, off)
        out = []
        for _ in range(n):
            v, off = item(b, off)
            out.append(v)
        return out, off

    def lay(b: bytes, off: int, fixed: list[tuple[int, int]]) -> tuple[Any, int]:
        raise Unsupported("an array of strings or messages has no columns")

    return read, lay


def _struct(msgdef: Any, defs: dict[str, Any], le: bool) -> Field:
    fields: list[tuple[str, Field]] = []
    if not msgdef.fields:  # ROS 2 writes an empty message as one uint8 (legacy IDL)
        fields.append(("", _prim("uint8", le, None)))
    for f in msgdef.fields:
        t = f.type
        array = None
        if t.is_array:
            array = t.array_size if t.is_fixed_size_array() else -1
        if t.is_primitive_type():
            if t.type == "string":
                read = _string(le)
                fields.append((f.name, read if array is None else _repeat(read[0], array, le)))
            elif t.type in PRIMITIVES:
                fields.append((f.name, _prim(t.type, le, array)))
            else:
                raise Unsupported(t.type)
            continue
        full = f"{t.pkg_name}/{t.type}"
        if full in defs:
            read = _struct(defs[full], defs, le)
        elif full in _BUILTIN:
            read = _fields([(name, _prim(kind, le, None)) for kind, name in _BUILTIN[full]])
        else:  # mcap-ros2-support says which
            raise Unsupported(f"no definition of {full} (field {f.name}) in the schema")
        fields.append((f.name, read if array is None else _repeat(read[0], array, le)))
    return _fields(fields)


def _fields(fields: list[tuple[str, Field]]) -> Field:
    """A message of ``fields`` read in order, as a dict (a field named "" is left out)."""

    def read(b: bytes, off: int) -> tuple[dict[str, Any], int]:
        out = {}
        for name, (r, _) in fields:
            out[name], off = r(b, off)
        out.pop("", None)
        return out, off

    def lay(b: bytes, off: int, fixed: list[tuple[int, int]]) -> tuple[dict[str, Any], int]:
        out = {}
        for name, (_, r) in fields:
            out[name], off = r(b, off, fixed)
        out.pop("", None)
        return out, off

    return read, lay


class Decoder:
    """Decodes CDR messages of one ros2msg schema: a call decodes one message into a dict,
    :meth:`columns` a run of messages of one layout at once."""

    def __init__(self, readers: dict[bool, Field]) -> None:
        self.readers = readers

    def __call__(self, b: bytes) -> dict[str, Any]:
        if len(b) < 4:
            raise ValueError(f"{len(b)} bytes, less than the 4 of a CDR header")
        if b[0] or b[1] > 1:  # not plain CDR: its layout differs, its numbers would be wrong
            kind = int.from_bytes(b[:2], "big")
            what = _KINDS.get(kind, "not a known CDR encapsulation")
            raise Encapsulation(
                f"encapsulation 0x{kind:04x} ({what}), which is not read; record the log in "
                "plain CDR (XCDR1, ROS 2's default)"
            )
        out: dict[str, Any] = self.readers[bool(b[1])][0](b, 4)[0]
        return out

    def columns(self, messages: Sequence[bytes]) -> dict[str, Any] | None:
        """The messages as one message of columns, each number's values an array (G,) and
        each array's (G, n), in the types a call gives them (a string None), when all G
        have the first one's layout: its length and encapsulation, and the same length of
        every sequence and string; else None (then each message is decoded alone, which
        says what is wrong with one)."""
        first = messages[0]
        if len(first) < 4 or first[0] or first[1] > 1:
            return None
        fixed = [(0, 4)]  # the encapsulation header
        try:
            tree, _ = self.readers[bool(first[1])][1](first, 4, fixed)
        except (Unsupported, ValueError, struct.error):
            return None
        size = len(first)
        if any(len(m) != size for m in messages):
            return None
        raw = np.frombuffer(b"".join(messages), np.uint8).reshape(len(messages), size)
        for start, width in fixed:
            part = raw[:, start : start + width]
            if (part != part[0]).any():
                return None
        return _columns(tree, raw)


def _columns(tree: Any, raw: np.ndarray) -> Any:
    """The layout ``tree`` filled with its values from the messages' bytes ``raw`` (G, L)."""
    if isinstance(tree, dict):
        return {name: _columns(t, raw) for name, t in tree.items()}
    if tree is None:  # a string
        return None
    off, dtype, n, flag = tree
    width = (1 if n is None else n) * dtype.itemsize
    values = np.ascontiguousarray(raw[:, off : off + width]).view(dtype)
    if n is None:
        values = values[:, 0]
    if flag:
        return values != 0
    return values if dtype.isnative else values.astype(dtype.newbyteorder("="))


def compile_decoder(name: str, text: str) -> Decoder | None:
    """A :class:`Decoder` of CDR messages of the ros2msg schema ``name`` (its text
    ``text``), or None if the schema has a type it does not read. A damaged message raises
    ValueError or struct.error."""
    defs = _msgdefs(name, text)
    try:
        top = defs[name]
        return Decoder({le: _struct(top, defs, le) for le in (True, False)})
    except Unsupported:
        return None


class Encoder:
    """Little-endian CDR of a flat message whose fields are ``(type, name)``, a type a
    primitive number or a sequence of them (``float64[]``), as ``mcap-ros2-support`` would
    write it (a test compares the bytes). Called on a message (a dict: numbers, and numpy
    arrays or lists), its bytes; :meth:`many` gives many messages' at once. Both put the
    values where :meth:`_layout` says."""

    def __init__(self, fields: Sequence[tuple[str, str]]) -> None:
        self.plan = []
        for kind, name in fields:
            code, _ = PRIMITIVES[kind.removesuffix("[]")]
            dtype = np.dtype("<" + code)
            pack = struct.Struct("<" + ("I" if kind.endswith("[]") else _STRUCT[code])).pack
            self.plan.append((name, kind.endswith("[]"), dtype, pack))
        self._layouts: dict[tuple[int, ...], list[tuple[int, int, int, bytes, bytes]]] = {}

    def _layout(self, lengths: tuple[int, ...]) -> list[tuple[int, int, int, bytes, bytes]]:
        """Each field's place in a message whose sequences have these lengths: its
        length's offset (-1 for a number), its values' offset and count, and the padding
        before each. Each value is aligned to its size after the 4-byte encapsulation
        header, as it is read (an empty sequence's values are not)."""
        got = self._layouts.get(lengths)
        if got is None:
            off, got, counts = 4, [], iter(lengths)
            for _, seq, dtype, _ in self.plan:
                at_len, count, pad = -1, 1, b""
                if seq:
                    at_len = _align(off, 4)
                    pad, off, count = bytes(at_len - off), at_len + 4, next(counts)
                at = _align(off, dtype.itemsize) if count else off
                got.append((at_len, at, count, pad, bytes(at - off)))
                off = at + count * dtype.itemsize
            self._layouts[lengths] = got
        return got

    def __call__(self, msg: dict[str, Any]) -> bytes:
        places = self._layout(tuple(len(msg[name]) for name, seq, *_ in self.plan if seq))
        parts = [b"\x00\x01\x00\x00"]
        for (name, seq, dtype, pack), place in zip(self.plan, places, strict=True):
            v, (_, _, count, pad, pad_data) = msg[name], place
            if seq:
                data = np.asarray(v).astype(dtype, copy=False).tobytes()
                parts += (pad, pack(count), pad_data, data)
            else:  # a numpy number as the Python one (struct takes no numpy bool)
                parts += (pad_data, pack(v.item() if isinstance(v, np.generic) else v))
        return b"".join(parts)

    def many(self, columns: dict[str, Any]) -> list[bytes]:
        """The bytes of m messages from each field's values in them: a number's ``(m,)``,
        a sequence's ``(m, L)``, of one length L in every message."""
        m = len(columns[self.plan[0][0]])
        cols = [np.asarray(columns[name]).reshape(m, -1) for name, *_ in self.plan]
        places = self._layout(
            tuple(c.shape[1] for c, p in zip(cols, self.plan, strict=True) if p[1])
        )
        _, last, count, _, _ = places[-1]
        buf = np.zeros((m, last + count * self.plan[-1][2].itemsize), dtype=np.uint8)
        buf[:, 1] = 1  # plain CDR, little-endian
        for c, (_, _, dtype, _), (at_len, at, count, _, _) in zip(
            cols, self.plan, places, strict=True
        ):
            if at_len >= 0:
                buf[:, at_len : at_len + 4].view("<u4")[:] = count
            buf[:, at : at + count * dtype.itemsize].view(dtype)[:] = c
        return [row.tobytes() for row in buf]
