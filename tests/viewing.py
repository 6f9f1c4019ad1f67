"""What the Foxglove-facing tests share (tests/test_viewing.py, tests/test_foxglove_check.py):
Foxglove's JSON-schema rules as a checker, the layout's plotted message paths resolved in a
schema, and a log re-recorded in process (a format-2 log made from the messages of any log).

The rules are those of the open-source Foxglove Studio's JSON-schema parser, foxglove/studio
``packages/mcap-support/src/parseJsonSchema.ts`` (``parseJsonSchema``; Lichtblick keeps it):
the root and every nested object are ``"type": "object"`` with ``properties``; each property has
ONE ``type``: ``boolean``, ``string`` (``contentEncoding`` absent or ``base64``), ``number``,
``integer``, ``object``, or ``array`` whose ``items`` have one of those types (a string item
without ``contentEncoding``); or a ``oneOf`` whose alternatives all have a number ``const``.
Anything else, ``"null"`` and a list of types included, makes it throw "Unsupported type" and
the app drops the whole topic. A Plot panel plots a field whose parsed type is in
``plotableRosTypes`` (foxglove/studio ``packages/studio-base/src/panels/Plot/types.ts``):
``bool`` and the numeric types (parseJsonSchema maps boolean to bool, number to float64,
integer to uint32).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

SCALARS = ("boolean", "string", "number", "integer")
PLOTTABLE = ("number", "integer", "boolean")


def foxglove_schema_problems(schema: Any, where: str = "") -> list[str]:
    """Every place where ``schema`` breaks Foxglove's JSON-schema rules (empty: none)."""
    if not isinstance(schema, dict) or schema.get("type") != "object":
        return [f'{where or "root"}: expected "type": "object"']
    props = schema.get("properties")
    if not isinstance(props, dict):
        return [f"{where or 'root'}: an object without properties"]
    out = []
    for name, field in props.items():
        at = f"{where}.{name}" if where else name
        if not isinstance(field, dict):
            out.append(f"{at}: not a schema")
        elif "oneOf" in field:
            alts = field["oneOf"]
            if not (
                isinstance(alts, list)
                and all(isinstance(a, dict) and type(a.get("const")) in (int, float) for a in alts)
            ):
                out.append(f"{at}: oneOf alternatives must have number values")
        elif field.get("type") == "object":
            out += foxglove_schema_problems(field, at)
        elif field.get("type") == "array":
            items = field.get("items")
            kind = items.get("type") if isinstance(items, dict) else None
            if kind == "object":
                out += foxglove_schema_problems(items, f"{at}[]")
            elif kind not in SCALARS:
                out.append(f"{at}[]: unsupported item type {json.dumps(kind)}")
            elif "contentEncoding" in items:
                out.append(f"{at}[]: contentEncoding on an array item")
        elif field.get("type") in SCALARS:
            enc = field.get("contentEncoding")
            if enc is not None and (field["type"] != "string" or enc != "base64"):
                out.append(f"{at}: unsupported contentEncoding {json.dumps(enc)}")
        else:
            out.append(f"{at}: unsupported type {json.dumps(field.get('type'))}")
    return out


def message_problems(schema: dict[str, Any], value: Any, where: str = "") -> list[str]:
    """Every value of a message whose JSON type is not its field's one type, or that is null, or
    a field the schema does not have."""
    kind = schema.get("type")
    at = where or "root"
    if value is None:
        return [f"{at}: null"]
    if kind == "object":
        if not isinstance(value, dict):
            return [f"{at}: not an object"]
        out = []
        for name, v in value.items():
            sub = schema["properties"].get(name)
            if sub is None:
                out.append(f"{at}.{name}: not in the schema")
            else:
                out += message_problems(sub, v, f"{where}.{name}" if where else name)
        return out
    if kind == "array":
        if not isinstance(value, list):
            return [f"{at}: not an array"]
        items = schema["items"]
        return [p for i, v in enumerate(value) for p in message_problems(items, v, f"{at}[{i}]")]
    ok = {
        "boolean": isinstance(value, bool),
        "string": isinstance(value, str),
        "integer": isinstance(value, int) and not isinstance(value, bool),
        "number": isinstance(value, (int, float)) and not isinstance(value, bool),
    }.get(str(kind), False)
    return [] if ok else [f"{at}: {json.dumps(value)} is not of type {kind}"]


_STEP = re.compile(r"\.([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")


def path_steps(fields: str) -> list[str | int]:
    """``.followers[2].e_p`` -> ['followers', 2, 'e_p'] (Foxglove's message-path syntax, the
    subset the shipped layout uses: fields and array indexes)."""
    steps: list[str | int] = []
    pos = 0
    for m in _STEP.finditer(fields):
        assert m.start() == pos, f"message path {fields!r}: cannot parse at {fields[pos:]!r}"
        steps.append(m.group(1) if m.group(1) else int(m.group(2)))
        pos = m.end()
    assert pos == len(fields), f"message path {fields!r}: cannot parse at {fields[pos:]!r}"
    return steps


def schema_at(schema: dict[str, Any], steps: list[str | int]) -> dict[str, Any]:
    """The schema of the field a message path names (a KeyError names what is missing)."""
    node = schema
    for step in steps:
        if isinstance(step, int):
            assert node["type"] == "array", f"[{step}] on a non-array"
            node = node["items"]
        else:
            node = node["properties"][step]
    return node


def value_at(message: Any, steps: list[str | int]) -> Any:
    """The value a message path names in one message, or None where a field is missing."""
    node = message
    for step in steps:
        if isinstance(step, int):
            if not isinstance(node, list) or step >= len(node):
                return None
            node = node[step]
        else:
            if not isinstance(node, dict) or step not in node:
                return None
            node = node[step]
    return node


def layout_panels(node: Any) -> set[str]:
    """The panel ids a layout's mosaic tree shows."""
    if isinstance(node, str):
        return {node}
    return layout_panels(node["first"]) | layout_panels(node["second"])


def plotted_paths(layout: dict[str, Any]) -> list[str]:
    """Every message path the layout's Plot panels plot."""
    return [
        p["value"]
        for key, cfg in layout["configById"].items()
        if key.startswith("Plot!")
        for p in cfg["paths"]
    ]


def rerecord(src: Path, dst: Path, scene: bool = True) -> dict[str, Any]:
    """Write to ``dst`` a log in this version's format of the run ``src`` holds: its run
    messages fed, in file order, to a ``RecorderCore`` in process (no Zenoh), as the recorder
    receives them. Returns the recorder's counts."""
    from formation.analysis.logfile import open_log
    from formation.contract.keys import Keys
    from formation.recorder.core import RecorderCore

    log = open_log(src)
    core = RecorderCore(Keys(log.run_id), log.scenario, out=dst, scene=scene)
    core.start_metadata()
    topics = {c.topic for c in log.run_channels}
    for topic, _ns, payload in log.messages(topics):
        core.on_sample(topic, payload)
    return core.finish()
