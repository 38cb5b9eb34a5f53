"""Message classes of proto/raytree.proto, built at import time.

The package carries the project's one .proto file and turns it into
descriptors itself, so it needs neither protoc nor generated code that must
match the installed protobuf runtime. The parser knows exactly the proto2
subset raytree.proto uses: enums, messages, optional/required/repeated
scalar, enum and message fields, and the [default = ...] and
[packed = true] options.
"""

from __future__ import annotations

import os
import re
from typing import Dict

from google.protobuf import descriptor_pb2, descriptor_pool

try:  # protobuf >= 4.21
    from google.protobuf.message_factory import GetMessageClass as _get_class
except ImportError:  # pragma: no cover - older protobuf
    from google.protobuf import message_factory as _mf

    def _get_class(desc):
        return _mf.MessageFactory().GetPrototype(desc)


_SCALARS = {
    "double": descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
    "float": descriptor_pb2.FieldDescriptorProto.TYPE_FLOAT,
    "uint32": descriptor_pb2.FieldDescriptorProto.TYPE_UINT32,
    "uint64": descriptor_pb2.FieldDescriptorProto.TYPE_UINT64,
    "int32": descriptor_pb2.FieldDescriptorProto.TYPE_INT32,
    "int64": descriptor_pb2.FieldDescriptorProto.TYPE_INT64,
    "bool": descriptor_pb2.FieldDescriptorProto.TYPE_BOOL,
    "string": descriptor_pb2.FieldDescriptorProto.TYPE_STRING,
    "bytes": descriptor_pb2.FieldDescriptorProto.TYPE_BYTES,
}
_LABELS = {
    "optional": descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL,
    "required": descriptor_pb2.FieldDescriptorProto.LABEL_REQUIRED,
    "repeated": descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED,
}


def _proto_path() -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    for path in (
        os.path.join(here, "raytree.proto"),  # installed: package data
        os.path.join(here, "..", "..", "..", "proto", "raytree.proto"),
    ):
        if os.path.exists(path):
            return path
    raise ImportError("raytree.proto is missing from the raytree package")


def _parse(text: str) -> descriptor_pb2.FileDescriptorProto:
    text = re.sub(r"//[^\n]*", "", text)
    fdp = descriptor_pb2.FileDescriptorProto()
    fdp.name = "raytree.proto"
    fdp.package = "raytree"
    fdp.syntax = "proto2"
    enums = set(re.findall(r"\benum\s+(\w+)", text))
    for name, body in re.findall(r"\benum\s+(\w+)\s*\{([^}]*)\}", text):
        e = fdp.enum_type.add(name=name)
        for vname, num in re.findall(r"(\w+)\s*=\s*(-?\d+)\s*;", body):
            e.value.add(name=vname, number=int(num))
    field_re = re.compile(
        r"(optional|required|repeated)\s+(\w+)\s+(\w+)\s*=\s*(\d+)"
        r"\s*(?:\[([^\]]*)\])?\s*;"
    )
    for name, body in re.findall(r"\bmessage\s+(\w+)\s*\{([^}]*)\}", text):
        m = fdp.message_type.add(name=name)
        for label, ftype, fname, num, opts in field_re.findall(body):
            f = m.field.add(name=fname, number=int(num), label=_LABELS[label])
            if ftype in _SCALARS:
                f.type = _SCALARS[ftype]
            elif ftype in enums:
                f.type = descriptor_pb2.FieldDescriptorProto.TYPE_ENUM
                f.type_name = ".raytree." + ftype
            else:
                f.type = descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE
                f.type_name = ".raytree." + ftype
            for key, value in re.findall(r"(\w+)\s*=\s*([\w.\-]+)", opts or ""):
                if key == "default":
                    f.default_value = value
                elif key == "packed":
                    f.options.packed = value == "true"
    return fdp


def _build() -> Dict[str, type]:
    with open(_proto_path(), encoding="utf-8") as f:
        fdp = _parse(f.read())
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    fd = pool.FindFileByName("raytree.proto")
    return {name: _get_class(desc) for name, desc in fd.message_types_by_name.items()}


MESSAGES = _build()
BuildRequest = MESSAGES["BuildRequest"]
Options = MESSAGES["Options"]
BuildResponse = MESSAGES["BuildResponse"]
Error = MESSAGES["Error"]
Info = MESSAGES["Info"]
Stats = MESSAGES["Stats"]
Ping = MESSAGES["Ping"]
ShmBuildRequest = MESSAGES["ShmBuildRequest"]
RegisterRegion = MESSAGES["RegisterRegion"]
UnregisterRegion = MESSAGES["UnregisterRegion"]
Region = MESSAGES["Region"]
