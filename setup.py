"""Build hook: generate the protobuf/gRPC stubs (tadpole/protos/build.py) before packaging."""

from __future__ import annotations

import importlib.util
import os

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = os.path.dirname(os.path.abspath(__file__))


class BuildPyWithProtos(build_py):
    def run(self) -> None:
        spec = importlib.util.spec_from_file_location(
            "tadpole_protos_build", os.path.join(HERE, "tadpole", "protos", "build.py")
        )
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        module.generate()
        super().run()


setup(cmdclass={"build_py": BuildPyWithProtos})
