"""ROS 2 type descriptions and their RIHS01 hashes (REP-2011), computed from message definitions.

ROS 2 (Iron and later) names every message type by a hash of its *type description*: the type's fields and,
recursively, those of every type it refers to. rmw_zenoh puts that hash in each topic's key expression and
liveliness token, so a subscriber only meets publishers whose definition matches its own. The hash is what
``rosidl_generator_type_description`` computes at build time:

- every field is ``{"name", "type": {"type_id", "capacity", "string_capacity", "nested_type_name"}}``, with
  ``type_id`` from ``type_description_interfaces/msg/FieldType`` (the value type's id, plus 48 for a fixed
  array, 96 for a bounded and 144 for an unbounded sequence); constants are not fields;
- the description is ``{"type_description": <the type>, "referenced_type_descriptions": [<every type it
  refers to, directly or not, sorted by name>]}``;
- the hash is ``RIHS01_`` and the SHA-256 of that object written as JSON with ``", "`` and ``": "`` as
  separators, keys in that order (the ``default_value`` of each field is left out of the hash).

The field definitions come from a :mod:`rosbags` type store (the ``.msg`` definitions of one ROS 2
release). :func:`type_hash` of ``sensor_msgs/msg/Range`` in Jazzy is the value ROS 2 Jazzy builds into
``sensor_msgs`` (``tests/test_ros2.py`` checks the types used here against those values).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from agent.errors import AgentError

RIHS01_PREFIX = "RIHS01_"
"""Prefix of a version-1 ROS interface hash string."""

_NESTED = 1
"""``FieldType.FIELD_TYPE_NESTED_TYPE``."""
_BOUNDED_STRING, _BOUNDED_WSTRING = 21, 22
_ARRAY, _BOUNDED_SEQUENCE, _UNBOUNDED_SEQUENCE = 48, 96, 144
"""Offsets added to a value type's id for its fixed arrays, bounded and unbounded sequences."""

FIELD_TYPE_IDS: dict[str, int] = {
    "int8": 2,
    "uint8": 3,
    "char": 3,  # a .msg char is an IDL uint8
    "int16": 4,
    "uint16": 5,
    "int32": 6,
    "uint32": 7,
    "int64": 8,
    "uint64": 9,
    "float32": 10,
    "float64": 11,
    "bool": 15,
    "byte": 16,  # a .msg byte is an IDL octet
    "octet": 16,
    "string": 17,
    "wstring": 18,
}
"""``type_description_interfaces/msg/FieldType`` ids of the ``.msg`` basic types."""

EMPTY_STRUCTURE_FIELD = "structure_needs_at_least_one_member"
"""The ``uint8`` member ROS 2 gives a message without fields (IDL structures cannot be empty)."""


class TypeDescriptionError(AgentError, ValueError):
    """A type (or a type it refers to) is not in the type store, or uses a type REP-2011 cannot name."""


def _value_type(node: tuple[Any, Any], where: str) -> tuple[int, int, str]:
    """``(type_id, string_capacity, nested_type_name)`` of a scalar field type from rosbags' field node."""
    kind, detail = node
    kind = int(kind)
    if kind == 1:  # BASE: (type name, string bound)
        name, bound = detail
        if name not in FIELD_TYPE_IDS:
            raise TypeDescriptionError(f"{where}: basic type {name!r} has no REP-2011 field type")
        type_id = FIELD_TYPE_IDS[name]
        if bound and name in ("string", "wstring"):
            return (_BOUNDED_STRING if name == "string" else _BOUNDED_WSTRING), int(bound), ""
        return type_id, 0, ""
    if kind == 2:  # NAME: a nested message
        return _NESTED, 0, str(detail)
    raise TypeDescriptionError(f"{where}: nested arrays of arrays cannot be described")


def _field_type(node: tuple[Any, Any], where: str) -> dict[str, Any]:
    kind, detail = node
    kind = int(kind)
    if kind in (1, 2):
        type_id, string_capacity, nested = _value_type(node, where)
        capacity = 0
    elif kind in (3, 4):  # ARRAY: (element node, length); SEQUENCE: (element node, bound or 0)
        element, size = detail
        type_id, string_capacity, nested = _value_type(element, where)
        if kind == 3:
            type_id, capacity = type_id + _ARRAY, int(size)
        elif size:
            type_id, capacity = type_id + _BOUNDED_SEQUENCE, int(size)
        else:
            type_id, capacity = type_id + _UNBOUNDED_SEQUENCE, 0
    else:
        raise TypeDescriptionError(f"{where}: unknown field kind {node!r}")
    return {
        "type_id": type_id,
        "capacity": capacity,
        "string_capacity": string_capacity,
        "nested_type_name": nested,
    }


def individual_description(typestore: Any, name: str) -> dict[str, Any]:
    """The ``IndividualTypeDescription`` of one type (its own fields only), without default values.

    Raises:
        TypeDescriptionError: the type is not in ``typestore`` or a field cannot be described.
    """
    try:
        _, fields = typestore.fielddefs[name]
    except KeyError as exc:
        raise TypeDescriptionError(f"type {name!r} is not in the type store") from exc
    described = [
        {"name": field_name, "type": _field_type(node, f"{name}.{field_name}")} for field_name, node in fields
    ]
    if not described:
        described = [
            {
                "name": EMPTY_STRUCTURE_FIELD,
                "type": {"type_id": 3, "capacity": 0, "string_capacity": 0, "nested_type_name": ""},
            }
        ]
    return {"type_name": name, "fields": described}


def type_description(typestore: Any, name: str) -> dict[str, Any]:
    """The full ``TypeDescription`` of ``name``: the type and every type it refers to, sorted by name.

    Raises:
        TypeDescriptionError: the type or one it refers to is not in ``typestore``.
    """
    top = individual_description(typestore, name)
    seen: dict[str, dict[str, Any]] = {}
    pending = [f["type"]["nested_type_name"] for f in top["fields"]]
    pending = [p for p in pending if p]
    while pending:
        nested = pending.pop()
        if nested in seen:
            continue
        seen[nested] = individual_description(typestore, nested)
        pending += [f["type"]["nested_type_name"] for f in seen[nested]["fields"]]
        pending = [p for p in pending if p]
    return {"type_description": top, "referenced_type_descriptions": [seen[k] for k in sorted(seen)]}


def hash_description(description: dict[str, Any]) -> str:
    """The RIHS01 hash string of a full type description (REP-2011's JSON form, default values left out)."""
    text = json.dumps(
        description, ensure_ascii=True, allow_nan=False, indent=None, separators=(", ", ": "), sort_keys=False
    )
    return RIHS01_PREFIX + hashlib.sha256(text.encode("utf-8")).hexdigest()


def type_hash(typestore: Any, name: str) -> str:
    """The RIHS01 hash of the message type ``name`` as defined in ``typestore``.

    Raises:
        TypeDescriptionError: the type or one it refers to is not in ``typestore``.
    """
    return hash_description(type_description(typestore, name))
