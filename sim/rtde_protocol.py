"""RTDE wire format (UR Real-Time Data Exchange, protocol version 2), controller side.

Every packet: big-endian header ``>HB`` (total size including the 3 header bytes, type byte), then
the payload. Written from UR's RTDE guide and from what the ur-rtde 1.6 client sends and expects;
used by the controller emulator :mod:`sim.ur_controller`.
"""

from __future__ import annotations

import struct

HEADER = struct.Struct(">HB")

# packet types
REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
SETUP_OUTPUTS = ord("O")
SETUP_INPUTS = ord("I")
START = ord("S")
PAUSE = ord("P")

# RTDE type name -> struct format (without byte order)
TYPE_FORMATS = {
    "DOUBLE": "d",
    "INT32": "i",
    "UINT32": "I",
    "UINT64": "Q",
    "UINT8": "B",
    "BOOL": "?",
    "VECTOR6D": "6d",
    "VECTOR3D": "3d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

# --- controller outputs (name -> RTDE type) ----------------------------------------------------
_V6 = "VECTOR6D"
OUTPUTS: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": _V6, "target_qd": _V6, "target_qdd": _V6, "target_current": _V6, "target_moment": _V6,
    "actual_q": _V6, "actual_qd": _V6, "actual_current": _V6, "joint_control_output": _V6,
    "actual_TCP_pose": _V6, "actual_TCP_speed": _V6, "actual_TCP_force": _V6,
    "target_TCP_pose": _V6, "target_TCP_speed": _V6,
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": _V6,
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": _V6,
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32",
    "euromap67_output_bits": "UINT32",
    "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    "ft_raw_wrench": _V6,
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": _V6,
    "script_control_line": "UINT32",
}
for _i in range(48):
    OUTPUTS[f"output_int_register_{_i}"] = "INT32"
    OUTPUTS[f"output_double_register_{_i}"] = "DOUBLE"
for _i in range(64, 128):
    OUTPUTS[f"output_bit_register_{_i}"] = "BOOL"
for _i in range(48):  # the controller also outputs its input registers (read back)
    OUTPUTS[f"input_int_register_{_i}"] = "INT32"
    OUTPUTS[f"input_double_register_{_i}"] = "DOUBLE"
OUTPUTS["input_bit_registers0_to_31"] = "UINT32"
OUTPUTS["input_bit_registers32_to_63"] = "UINT32"

# --- controller inputs (name -> RTDE type) -----------------------------------------------------
INPUTS: dict[str, str] = {
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": _V6,
}
for _i in range(48):
    INPUTS[f"input_int_register_{_i}"] = "INT32"
    INPUTS[f"input_double_register_{_i}"] = "DOUBLE"
for _i in range(64, 128):
    INPUTS[f"input_bit_register_{_i}"] = "BOOL"


def pack(ptype: int, payload: bytes = b"") -> bytes:
    return HEADER.pack(HEADER.size + len(payload), ptype) + payload


def parse_names(payload: bytes) -> list[str]:
    """Comma-separated variable names (ur-rtde sends a trailing comma)."""
    return [n.strip() for n in payload.decode("ascii", "replace").split(",") if n.strip()]


class Recipe:
    """A set of named variables with their packed layout."""

    def __init__(self, recipe_id: int, names: list[str], table: dict[str, str]) -> None:
        self.id = recipe_id
        self.names = names
        self.types = [table.get(n, "NOT_FOUND") for n in names]
        self.valid = "NOT_FOUND" not in self.types
        self.sizes = []  # number of scalars per variable
        fmt = ">B"
        if self.valid:
            for t in self.types:
                f = TYPE_FORMATS[t]
                fmt += f
                self.sizes.append(int(f[:-1]) if len(f) > 1 else 1)
        self.struct = struct.Struct(fmt)
        self._body = struct.Struct(">" + fmt[2:])  # the variables without the recipe id
        self._scalars = all(n == 1 for n in self.sizes)

    def types_reply(self) -> bytes:
        return bytes([self.id if self.valid else 0]) + ",".join(self.types).encode()

    def pack_outputs(self, values: dict) -> bytes:
        flat: list = [self.id]
        for name, n in zip(self.names, self.sizes):
            v = values[name]
            if n == 1:
                flat.append(v)
            else:
                flat.extend(v)
        return pack(DATA_PACKAGE, self.struct.pack(*flat))

    def unpack_inputs(self, payload: bytes) -> dict:
        """Decode a data package (payload after the recipe id byte). Tolerates short packets: only
        the variables fully present are returned."""
        if self.valid and len(payload) >= self._body.size:  # the whole package, in one unpack
            vals = self._body.unpack_from(payload)
            if self._scalars:
                return dict(zip(self.names, vals))
            out, off = {}, 0
            for name, n in zip(self.names, self.sizes):
                out[name] = vals[off] if n == 1 else vals[off:off + n]
                off += n
            return out
        out = {}
        off = 0
        for name, t in zip(self.names, self.types):
            f = ">" + TYPE_FORMATS[t]
            sz = struct.calcsize(f)
            if off + sz > len(payload):
                break
            vals = struct.unpack_from(f, payload, off)
            out[name] = vals[0] if len(vals) == 1 else vals
            off += sz
        return out
