#!/usr/bin/env python3
"""Writes tests/data/wrong-output.onnx: an ONNX model that takes the contour detector's input
([1, 3, 320, 320] f32) but gives [1, 3, 160, 160] (a 2x2 average pool), for the test that such
a model is refused with its output shape. Hand-encoded protobuf: no `onnx` package needed."""

import sys


def varint(n):
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def field(num, wire, payload):
    key = varint((num << 3) | wire)
    if wire == 0:
        return key + varint(payload)
    return key + varint(len(payload)) + payload


def string(num, s):
    return field(num, 2, s.encode() if isinstance(s, str) else s)


def ints_attribute(name, values):
    # AttributeProto: name = 1, ints = 8 (repeated int64), type = 20 (INTS = 7).
    body = string(1, name)
    for v in values:
        body += field(8, 0, v)
    body += field(20, 0, 7)
    return body


def value_info(name, dims):
    # ValueInfoProto { name = 1, type = 2 { tensor_type = 1 { elem_type = 1 (FLOAT), shape = 2 } } }
    shape = b"".join(field(1, 2, field(1, 0, d)) for d in dims)
    tensor = field(1, 0, 1) + (field(2, 2, shape) if dims else b"")
    return string(1, name) + field(2, 2, field(1, 2, tensor))


node = (
    string(1, "x")
    + string(2, "y")
    + string(4, "AveragePool")
    + field(5, 2, ints_attribute("kernel_shape", [2, 2]))
    + field(5, 2, ints_attribute("strides", [2, 2]))
)
graph = (
    field(1, 2, node)
    + string(2, "wrong_output")
    + field(11, 2, value_info("x", [1, 3, 320, 320]))
    + field(12, 2, value_info("y", []))
)
model = field(1, 0, 7) + field(8, 2, string(1, "") + field(2, 0, 13)) + field(7, 2, graph)

out = sys.argv[1] if len(sys.argv) > 1 else "tests/data/wrong-output.onnx"
with open(out, "wb") as f:
    f.write(model)
print(f"wrote {out}: {len(model)} bytes")
