"""Regenerate the Python stubs from the .proto files in this folder.

    python -m onboard.cloud.oip.generate

The messages are built into a private descriptor pool (not protobuf's default pool), so this
package can be imported in the same process as tritonclient, whose own stubs register the same
``inference.*`` message names.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]
PROTOS = ("open_inference_grpc.proto", "serving_metrics.proto")
_DEFAULT = "DESCRIPTOR = _descriptor_pool.Default().AddSerializedFile("
_PRIVATE = ("# A private pool, so that tritonclient's identically named messages can coexist.\n"
            "POOL = _descriptor_pool.DescriptorPool()\n"
            "DESCRIPTOR = POOL.AddSerializedFile(")


def main() -> int:
    from grpc_tools import protoc  # build-time only (grpcio-tools, a dev dependency)

    rel = [str((HERE / p).relative_to(ROOT)) for p in PROTOS]
    args = ["protoc", f"-I{ROOT}", f"--python_out={ROOT}", f"--grpc_python_out={ROOT}", *rel]
    if protoc.main(args) != 0:
        print("protoc failed", file=sys.stderr)
        return 1
    for proto in PROTOS:
        pb2 = HERE / proto.replace(".proto", "_pb2.py")
        text = pb2.read_text()
        if _DEFAULT not in text:
            print(f"{pb2}: unexpected generated code; update generate.py", file=sys.stderr)
            return 1
        pb2.write_text(re.sub(re.escape(_DEFAULT), _PRIVATE, text, count=1))
    print("generated:", ", ".join(p.replace(".proto", "_pb2*.py") for p in PROTOS))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
