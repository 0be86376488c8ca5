"""A recording's derived channels, in one place: which bus key carries what, and the JSON side
channels' documents with their JSON schemas (one dict per message type, :data:`JSON_SCHEMAS`).

The recorder (cell/runtime/record.py) writes every bus message raw on its key (message encoding
``servocell.v1``: what replay reads) and, beside it, channels a viewer understands: Foxglove's
images, calibration, annotations and transforms (cell/runtime/foxglove_channels.py) and, for every
message but frames, a JSON document on ``/<key under the cell>`` (``/arm/cmd``, ``/camera/cam0/features``,
``/health/servo`` ...; every ``operator`` or ``operator/<identity>`` key on ``/operator``, the identity
in the document). The derived topics start with ``/`` and do not name the cell: one Foxglove layout
(deploy/foxglove-layout.json) opens the recording of any cell whose camera is ``cam0``.

Nothing here imports Zenoh or the Foxglove SDK: ``servocell replay`` uses :func:`route` too.
"""

from __future__ import annotations

import enum
import json
import math
from dataclasses import dataclass

import numpy as np

from servocell.cell.runtime import messages as msg

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


@dataclass(frozen=True)
class Route:
    """What a bus key is: ``kind`` (one of :data:`KINDS`), the camera / node / operator identity it names."""

    kind: str
    rel: str  # the key under servocell/<cell>/
    camera: str | None = None
    node: str | None = None  # health/<node>
    identity: str | None = None  # operator/<identity> (None: the bare operator key)

    @property
    def expected(self) -> msg.MsgType | None:
        """The message type this key carries (None: a key the cell does not define)."""
        return KINDS.get(self.kind)

    @property
    def json_topic(self) -> str:
        """The JSON side channel's topic: every operator key shares ``/operator``."""
        return "/operator" if self.kind == "operator" else "/" + self.rel


KINDS = {"frame": msg.MsgType.FRAME, "features": msg.MsgType.FEATURES, "lines": msg.MsgType.LINES,
         "arm_cmd": msg.MsgType.TWIST, "arm_state": msg.MsgType.ARM_STATE, "laser_cmd": msg.MsgType.LASER_CMD,
         "laser_state": msg.MsgType.LASER_STATE, "operator": msg.MsgType.OPERATOR, "health": msg.MsgType.HEALTH}
_FIXED = {"arm/cmd": "arm_cmd", "arm/state": "arm_state", "laser/cmd": "laser_cmd", "laser/state": "laser_state"}
_CAMERA_KINDS = {"frame": "frame", "features": "features", "lines": "lines"}


def route(cell: str, key: str, prefix: str = "servocell") -> Route | None:
    """The route of ``key`` on cell ``cell``'s bus (cell/runtime/bus.py Keys), or None if the key is not
    under ``<prefix>/<cell>/``. A key under the cell that the cell does not define is ``kind="other"``.
    ``operator`` and any key under ``operator/`` (one per identity once the bus authenticates its
    operators) are ``kind="operator"``."""
    root = f"{prefix}/{cell}/"
    if not key.startswith(root) or len(key) == len(root):
        return None
    rel = key[len(root):]
    parts = rel.split("/")
    if rel in _FIXED:
        return Route(_FIXED[rel], rel)
    if parts[0] == "operator":
        return Route("operator", rel, identity="/".join(parts[1:]) or None)
    if len(parts) == 3 and parts[0] == "camera" and parts[2] in _CAMERA_KINDS and parts[1]:
        return Route(_CAMERA_KINDS[parts[2]], rel, camera=parts[1])
    if len(parts) == 2 and parts[0] == "health" and parts[1]:
        return Route("health", rel, node=parts[1])
    return Route("other", rel)


def is_operator_key(cell: str, key: str) -> bool:
    r = route(cell, key)
    return r is not None and r.kind == "operator"


# --- JSON documents and their schemas ----------------------------------------------------------


def _num(nullable: bool = False, description: str = "") -> dict:
    s: dict = {"type": ["number", "null"] if nullable else "number"}
    if description:
        s["description"] = description
    return s


def _int(description: str = "", minimum: int | None = 0) -> dict:
    s: dict = {"type": "integer"}
    if minimum is not None:
        s["minimum"] = minimum
    if description:
        s["description"] = description
    return s


def _str(description: str = "", enum_values: list[str] | None = None) -> dict:
    s: dict = {"type": "string"}
    if enum_values is not None:
        s["enum"] = list(enum_values)
    if description:
        s["description"] = description
    return s


def _vec(n: int, item: dict, description: str = "") -> dict:
    s = {"type": "array", "items": item, "minItems": n, "maxItems": n}
    if description:
        s["description"] = description
    return s


def _code(e: type[enum.IntEnum], what: str) -> tuple[dict, dict]:
    """An enum as its wire code and its name."""
    return ({"type": "integer", "enum": [int(v) for v in e], "description": f"{what} code ({e.__name__})"},
            {"type": "string", "enum": [v.name for v in e], "description": f"{what} name"})


def _doc(title: str, description: str, props: dict, required: list[str] | None = None,
         additional: bool = False) -> dict:
    common = {"seq": _int("sequence number (per publisher and key)"),
              "stamp_ns": _int("capture time, monotonic ns of the source (the frame's for features, lines, twists)",
                               minimum=None)}
    properties = {**common, **props}
    return {"$schema": JSON_SCHEMA_DIALECT, "title": title, "description": description, "type": "object",
            "properties": properties,
            "required": list(properties) if required is None else ["seq", "stamp_ns", *required],
            "additionalProperties": additional}


_px = _num(nullable=True)  # a pixel coordinate: null where the wire has NaN (a mark not seen)
_feature_status, _feature_status_name = _code(msg.FeatureStatus, "tracker status")
_twist_status, _twist_status_name = _code(msg.TwistStatus, "law status")
_line_status, _line_status_name = _code(msg.LineStatus, "lines tracker status")
_op_command, _op_command_name = _code(msg.OperatorCommand, "operator command")
_obj_any = {"type": "object"}
_latency = {"type": "object",
            "description": "percentiles over the node's window (cell/runtime/nodes/base.py percentiles_ms)",
            "properties": {"count": _int(), "p50_ms": _num(), "p99_ms": _num(), "max_ms": _num(), "mean_ms": _num()},
            "required": ["count"]}
_opt_str = {"type": ["string", "null"]}

#: one JSON schema per message type: the documents the recorder writes on the JSON side channels
#: (schema name ``servocell.<TYPE>``, encoding jsonschema). :func:`json_doc` builds them.
JSON_SCHEMAS: dict[msg.MsgType, dict] = {
    msg.MsgType.FEATURES: _doc(
        "servocell.FEATURES", "The tracked marks of one frame (points task), in the taught marks' order.",
        {"points": {"type": "array", "items": _vec(2, _px), "description": "n x (u, v) px, null for a mark not seen"},
         "frame_seq": _int("sequence number of the frame"), "status": _feature_status,
         "status_name": _feature_status_name, "seen": _int("marks seen this frame")}),
    msg.MsgType.LINES: _doc(
        "servocell.LINES", "The trihedron's image and the laser spot of one frame (lines task).",
        {"junction": _vec(2, _px, "px (null when not tracking)"), "ends": _vec(3, _vec(2, _px), "the far ends, px"),
         "lines": _vec(3, _vec(3, _px), "image lines (a, b, c), a^2 + b^2 = 1, px"),
         "laser_s": _num(nullable=True, description="the spot along the epipolar line, px (null: no spot)"),
         "laser_confidence": _num(description="0-1"), "status": _line_status, "status_name": _line_status_name,
         "frame_seq": _int("sequence number of the frame"), "reason": _str("why not tracking")}),
    msg.MsgType.TWIST: _doc(
        "servocell.TWIST", "The servo core's camera twist (arm/cmd).",
        {"twist": _vec(6, _num(), "(vx, vy, vz, wx, wy, wz) in the camera frame, m/s and rad/s"),
         "status": _twist_status, "status_name": _twist_status_name,
         "error_norm": _num(nullable=True, description="the law's error norm (points: image error, px; lines: "
                                                        "orientation error, deg; null: none)"),
         "frame_seq": _int("the frame it was computed from (0: none)"), "reason": _str()}),
    msg.MsgType.ARM_STATE: _doc(
        "servocell.ARM_STATE", "The arm node's state (arm/state).",
        {"T_base_tcp": _vec(4, _vec(4, _num()), "the TCP in the base frame, 4 x 4, m"),
         "tcp_twist": _vec(6, _num(), "TCP twist in the base frame"),
         "status": _str(enum_values=list(msg.ARM_STATUSES)), "reason": _str()}),
    msg.MsgType.LASER_CMD: _doc("servocell.LASER_CMD", "A laser command (laser/cmd).", {"on": {"type": "boolean"}}),
    msg.MsgType.LASER_STATE: _doc(
        "servocell.LASER_STATE", "The laser node's state (laser/state).",
        {"status": _str(enum_values=list(msg.LASER_STATUSES)), "reason": _str()}),
    msg.MsgType.OPERATOR: _doc(
        "servocell.OPERATOR", "An operator command (operator, operator/<identity>).",
        {"command": _op_command, "command_name": _op_command_name, "reason": _str(),
         "identity": {"type": ["string", "null"], "description": "the key's identity (operator/<identity>), "
                                                                  "null on the bare operator key"}}),
    msg.MsgType.HEALTH: _doc(
        "servocell.HEALTH", "A node's health (health/<node>, 5 Hz); fields of all nodes, each optional.",
        {"info": {"type": "object", "additionalProperties": True, "properties": {
            "node": _str(), "kind": _str(), "state": _str(), "reason": _opt_str, "priority": _opt_str,
            "counters": {"type": "object", "additionalProperties": {"type": "integer"}},
            "loop": {"type": "object", "additionalProperties": {"type": ["number", "null"]}},
            "last_malformed": _opt_str, "operator": _opt_str,
            "hop": {"type": "object", "additionalProperties": _latency},
            # servo core
            "law_status": _opt_str, "converged": {"type": ["boolean", "null"]}, "error_px": _num(nullable=True),
            "averaged_error_px": _num(nullable=True), "error_text": _opt_str,
            "zero_reasons": {"type": "object", "additionalProperties": {"type": "integer"}},
            "phase": _opt_str, "orientation_error_deg": _num(nullable=True), "image_line_error": _num(nullable=True),
            "laser_error_px": _num(nullable=True),
            # arm node
            "arm_status": _opt_str, "moving": {"type": ["boolean", "null"]}, "enabled": {"type": ["boolean", "null"]},
            "latency": {**_latency, "description": "capture -> arm command"},
            "latency_arrival": {**_latency, "description": "capture -> the twist's arrival at the arm node"},
            "stop_events": {"type": "array"}, "lost_nodes": {"type": "array", "items": _str()},
            "last_motion": {"type": ["object", "null"]},
            # laser node
            "laser_status": _opt_str, "target": _opt_str}}}),
}


def json_doc(m: msg.Message, r: Route | None = None) -> dict:
    """The JSON side channel's document of a decoded message (not a FRAME): its fields, NaN as null,
    enum fields as their code and their name (``status`` and ``status_name``); FEATURES also count
    the marks seen; OPERATOR names the key's identity."""
    t = m.header.type
    if t is msg.MsgType.FRAME:
        raise ValueError("frames have no JSON document (the recorder writes them as foxglove.RawImage)")
    doc = {"seq": m.header.seq, "stamp_ns": m.header.stamp_ns}
    for k, v in vars(m.body).items():
        if isinstance(v, np.ndarray):
            if v.dtype.kind == "f" and not np.isfinite(v).all():
                v = np.where(np.isfinite(v), v, None)
            doc[k] = v.tolist()
        elif isinstance(v, enum.IntEnum):
            doc[k], doc[f"{k}_name"] = int(v), v.name
        else:
            doc[k] = _finite(v)
    if t is msg.MsgType.FEATURES:
        p = m.body.points
        doc["seen"] = int(np.count_nonzero(np.all(np.isfinite(p), axis=1))) if p.size else 0
    elif t is msg.MsgType.OPERATOR:
        doc["identity"] = r.identity if r is not None else None
    return doc


_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"), default=msg._json_default)


def encode_json_doc(doc: dict) -> bytes:
    """Strict JSON (no NaN tokens: a viewer's parser refuses them)."""
    return _ENCODER.encode(doc).encode()


def _finite(v):
    """A JSON value with every non-finite float (a HEALTH's NaN error) as null."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return _finite(v.item())
    return v


def schema_bytes(t: msg.MsgType) -> bytes:
    return json.dumps(JSON_SCHEMAS[t], sort_keys=True).encode()
