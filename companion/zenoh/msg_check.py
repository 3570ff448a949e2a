"""Holds ``px4_msgs``' field lists, constants and type hashes to a PX4 source tree's ``msg/`` and ``type_hashes.txt``.

For tests and the lab only: the flight uses the field lists written in ``px4_msgs``. ``parse_msg`` reads
PX4's .msg text (fields and constants; comments and ``# TOPICS`` lines dropped; a field of a message type
keeps that type's name, so a nested type shows as a non-primitive type). ``python -m
companion.zenoh.msg_check [PX4_REFERENCE_DIR]`` prints every mismatch and exits 1 on any.
"""

from __future__ import annotations

import os
import re
import struct
import sys
from pathlib import Path
from typing import NamedTuple

from companion.zenoh.cdr import PRIMITIVES, Field


def _default_reference() -> Path:
    configured = os.environ.get("PX4_SITL")
    script = Path(configured) if configured else Path(__file__).resolve().parents[3] / "shared/px4-sitl/px4-sitl"
    return script.parent / "2026-05"


DEFAULT_REFERENCE = _default_reference()
"""PX4 2026-05 reference files: beside the ``px4-sitl`` script of ``PX4_SITL``, else ../shared/px4-sitl/."""
_LINE = re.compile(r"^(?P<type>[A-Za-z_][\w/]*)(?:\[(?P<count>\d*)\])?\s+(?P<name>[A-Za-z_]\w*)"
                   r"\s*(?:=\s*(?P<value>.+))?$")


class MsgDefinition(NamedTuple):
    """A parsed .msg: fields in order, constants by name."""

    fields: tuple[Field, ...]
    constants: dict[str, int | float | bool | str]


def _value(text: str, type_name: str):
    text = text.strip()
    if type_name == "bool":
        return text.lower() in ("true", "1")
    if type_name.startswith("float"):
        return float(text)
    if type_name in ("string", "char"):
        return text.strip("'\"")
    return int(text, 0)


def parse_msg(text: str) -> MsgDefinition:
    """.msg text -> fields [(name, type, count)] and constants; raises ValueError naming a line it cannot read."""
    fields, constants = [], {}
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        m = _LINE.match(line)
        if not m:
            raise ValueError(f"line {number}: cannot read {raw.strip()!r}")
        if m["value"] is not None:
            constants[m["name"]] = _value(m["value"], m["type"])
        elif m["count"] == "":
            raise ValueError(f"line {number}: unbounded array {m['name']!r} has no fixed CDR layout")
        else:
            fields.append(Field(m["name"], m["type"], int(m["count"]) if m["count"] else 0))
    return MsgDefinition(tuple(fields), constants)


def uorb_struct_size(fields) -> int:
    """Bytes of PX4's uORB struct (``orb_metadata.o_size``) of flat ``fields``: sorted by size, padded at the end.

    PX4's bridge drops an inbound payload longer than this + 4, and sends this + 4 + 24 bytes (its
    CDR_SAFETY_MARGIN) for every outbound one.
    """
    fields = [Field(*f) for f in fields]
    total = sum(struct.calcsize(PRIMITIVES[f.type]) * max(f.count, 1) for f in fields)
    return total + -total % max(struct.calcsize(PRIMITIVES[f.type]) for f in fields)


def find_msg(reference: Path, name: str) -> Path:
    """The current definition of message ``name`` in ``reference/msg`` (versioned/ first, never px4_msgs_old/)."""
    for candidate in (reference / "msg" / "versioned" / f"{name}.msg", reference / "msg" / f"{name}.msg"):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"{name}.msg not in {reference / 'msg'} or its versioned/")


def load_type_hashes(path: Path) -> dict[str, str]:
    """type_hashes.txt ('Type hash' lines, '#' comments) -> {type name: 64-hex-digit hash}."""
    hashes = {}
    for line in Path(path).read_text().splitlines():
        parts = line.split("#", 1)[0].split()
        if len(parts) == 2:
            hashes[parts[0]] = parts[1].lower()
    return hashes


def mismatches(reference: Path = DEFAULT_REFERENCE) -> list[str]:
    """Every difference between ``px4_msgs`` (fields, constants, hashes) and ``reference``, one line each."""
    from companion.zenoh import px4_msgs

    hashes = load_type_hashes(reference / "type_hashes.txt")
    found = []
    for msg in px4_msgs.BY_TOPIC.values():
        definition = parse_msg(find_msg(reference, msg.name).read_text())
        if definition.fields != msg.fields:
            found.append(f"{msg.name}: fields differ from {find_msg(reference, msg.name)}")
        if hashes.get(msg.name) != msg.type_hash:
            found.append(f"{msg.name}: type hash {msg.type_hash} != {hashes.get(msg.name)} of type_hashes.txt")
        for const, value in px4_msgs.constants_of(msg.name).items():
            if definition.constants.get(const) != value:
                found.append(f"{msg.name}.{const} = {value}, the .msg has {definition.constants.get(const)}")
    return found


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    reference = Path(args[0]) if args else DEFAULT_REFERENCE
    if not (reference / "type_hashes.txt").is_file():
        print(f"msg_check: no type_hashes.txt in {reference}", file=sys.stderr)
        return 2
    found = mismatches(reference)
    for line in found:
        print(line)
    if not found:
        print(f"msg_check: px4_msgs matches {reference}")
    return 1 if found else 0


if __name__ == "__main__":
    raise SystemExit(main())
