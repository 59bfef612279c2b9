"""Generate the protobuf and gRPC stubs from protos/*.proto (run by setup.py's build_py).

The stubs are generated, never hand-placed or committed. protoc sees this folder under
the virtual path `tadpole/protos`, so the stubs import each other as
`tadpole.protos.<name>_pb2` and need no PYTHONPATH tricks (grpc/grpc#29390).

By hand: `python tadpole/protos/build.py` (or `make protos`).
"""

from __future__ import annotations

import glob
import os
import shutil
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))


def generate(src: str = HERE) -> list[str]:
    """Run protoc over every .proto in `src`; return the files written."""
    from grpc_tools import protoc  # build-time dependency (pyproject build-system)

    protos = sorted(glob.glob(os.path.join(src, "*.proto")))
    include = os.path.join(os.path.dirname(protoc.__file__), "_proto")
    written = []
    with tempfile.TemporaryDirectory() as out:
        args = [
            "protoc",
            f"-I{include}",
            f"-Itadpole/protos={src}",
            f"--python_out={out}",
            f"--pyi_out={out}",
            f"--grpc_python_out={out}",
            *protos,
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed on {protos}")
        for path in sorted(glob.glob(os.path.join(out, "tadpole", "protos", "*"))):
            shutil.copy(path, src)
            written.append(os.path.join(src, os.path.basename(path)))
    return written


if __name__ == "__main__":
    for path in generate():
        print(path)
