"""CDR (XCDR1, little-endian) layouts of flat messages: primitives and fixed arrays, as PX4's Zenoh bridge sends them.

A payload is the 4-byte encapsulation header ``00 01 00 00`` (CDR_LE) and then the fields in order, each
aligned to its own size counted from the first byte after the header, arrays inline. ``CdrLayout`` turns a
field list into one precompiled ``struct.Struct`` (explicit pad bytes, no native alignment) and a decoder
and an encoder generated once for it: a decode is one ``unpack_from`` and the building of one NamedTuple,
an encode is one ``pack``. Bytes after the fields are ignored on decode (PX4 sends some); encode writes
exactly the fields.
"""

from __future__ import annotations

import collections
import keyword
import struct
from typing import NamedTuple

ENCAPSULATION = b"\x00\x01\x00\x00"
"""CDR_LE representation identifier and zero options: the header of every payload encoded here."""
_REPRESENTATION = ENCAPSULATION[:2]

PRIMITIVES: dict[str, str] = {
    "bool": "?", "int8": "b", "uint8": "B", "int16": "h", "uint16": "H", "int32": "i", "uint32": "I",
    "int64": "q", "uint64": "Q", "float32": "f", "float64": "d", "byte": "B", "char": "B",
}
"""ROS/uORB primitive type name -> struct code; alignment = size."""


class CdrError(ValueError):
    """A payload or a value that does not fit a layout (one-line message)."""


class Field(NamedTuple):
    """One field: ``count`` 0 for a scalar, N for a fixed array of N."""

    name: str
    type: str
    count: int = 0


class CdrLayout:
    """The CDR layout of one flat message type.

    ``size`` is the field bytes without the header; ``offsets`` maps a field to its offset after the header.
    ``decode(payload)`` -> NamedTuple (``tuple_type``; arrays as tuples), ``encode(**fields)`` -> payload with
    header (missing fields zero, arrays any sequence of the right length).
    """

    def __init__(self, name: str, fields):
        self.name = name
        self.fields = tuple(Field(*f) for f in fields)
        codes, offsets, offset = ["<"], {}, 0
        for f in self.fields:
            self._check_field(f)
            code = PRIMITIVES[f.type]
            align = struct.calcsize(code)
            pad = -offset % align
            if pad:
                codes.append(f"{pad}x")
            offsets[f.name] = offset + pad
            n = max(f.count, 1)
            codes.append(f"{n}{code}" if f.count else code)
            offset += pad + n * align
        self.size = offset
        self.offsets = offsets
        self.struct = struct.Struct("".join(codes))
        assert self.struct.size == self.size
        self.payload_size = len(ENCAPSULATION) + self.size
        self.tuple_type = collections.namedtuple(name, [f.name for f in self.fields])
        self.decode = self._build_decoder()
        self.encode = self._build_encoder()

    def _check_field(self, f: Field) -> None:
        if f.type not in PRIMITIVES:
            raise CdrError(f"{self.name}.{f.name}: type {f.type!r} is not a CDR primitive (nested types unsupported)")
        if not f.name.isidentifier() or keyword.iskeyword(f.name) or f.name.startswith("_"):
            raise CdrError(f"{self.name}: field name {f.name!r} is not usable")
        if not isinstance(f.count, int) or f.count < 0:
            raise CdrError(f"{self.name}.{f.name}: array length {f.count!r} is not a count")

    def _build_decoder(self):
        items, i = [], 0
        for f in self.fields:
            if f.count:
                items.append(f"_f[{i}:{i + f.count}]")
                i += f.count
            else:
                items.append(f"_f[{i}]")
                i += 1
        source = (
            "def decode(payload):\n"
            f"    if payload[:2] != _REP or len(payload) < {self.payload_size}:\n"
            "        raise _bad_payload(payload)\n"
            "    _f = _unpack_from(payload, 4)\n"
            f"    return _make(({', '.join(items)},))\n"
        )
        scope = {"_REP": _REPRESENTATION, "_bad_payload": self._bad_payload,
                 "_unpack_from": self.struct.unpack_from, "_make": self.tuple_type._make}
        exec(compile(source, f"<cdr decode {self.name}>", "exec"), scope)
        decode = scope["decode"]
        decode.__doc__ = f"CDR payload (header + at least {self.size} bytes) -> {self.name} NamedTuple."
        return decode

    def _build_encoder(self):
        params, args, checks, zeros = [], [], [], {}
        for f in self.fields:
            if f.count:
                zero = (False if f.type == "bool" else 0,) * f.count
                zeros[f"_z_{f.name}"] = zero
                params.append(f"{f.name}=_z_{f.name}")
                args.append(f"*{f.name}")
                checks.append(f"len({f.name}) != {f.count}")
            else:
                params.append(f"{f.name}={'False' if f.type == 'bool' else '0'}")
                args.append(f.name)
        check = (f"        if {' or '.join(checks)}:\n            raise _bad_lengths(locals())\n"
                 if checks else "")
        source = (
            f"def encode(*, {', '.join(params)}, **_unknown):\n"
            "    if _unknown:\n"
            f"        raise _CdrError(f'{self.name}: no field {{\", \".join(_unknown)}}')\n"
            "    try:\n"
            f"{check}"
            f"        return _pack(_HDR, {', '.join(args)})\n"
            "    except (TypeError, _struct_error) as _e:\n"
            f"        raise _CdrError(f'{self.name}: {{_e}}') from None\n"
        )
        scope = {"_HDR": ENCAPSULATION, "_CdrError": CdrError, "_struct_error": struct.error,
                 "_bad_lengths": self._bad_lengths, "_pack": struct.Struct("<4s" + self.struct.format[1:]).pack,
                 **zeros}
        exec(compile(source, f"<cdr encode {self.name}>", "exec"), scope)
        encode = scope["encode"]
        encode.__doc__ = f"{self.name} fields as keywords (missing = zero) -> CDR payload of {self.payload_size} bytes."
        return encode

    def _bad_payload(self, payload) -> CdrError:
        if len(payload) >= 2 and bytes(payload[:2]) != _REPRESENTATION:
            return CdrError(f"{self.name}: encapsulation header {bytes(payload[:4]).hex()}, "
                            f"expected {ENCAPSULATION.hex()} (CDR little-endian)")
        return CdrError(f"{self.name}: payload of {len(payload)} bytes, needs {self.payload_size}")

    def _bad_lengths(self, values: dict) -> CdrError:
        wrong = [f"{f.name} has {len(values[f.name])} items, needs {f.count}"
                 for f in self.fields if f.count and len(values[f.name]) != f.count]
        return CdrError(f"{self.name}: {'; '.join(wrong)}")

    def __repr__(self) -> str:
        return f"CdrLayout({self.name!r}, {len(self.fields)} fields, {self.size} bytes)"
