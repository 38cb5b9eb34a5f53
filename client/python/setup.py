"""Copies the project's one proto/raytree.proto into the package when it
is built, so the installed package carries the schema it decodes with."""

import os
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = os.path.dirname(os.path.abspath(__file__))
PROTO = os.path.join(HERE, "..", "..", "proto", "raytree.proto")


class BuildPy(build_py):
    def run(self):
        super().run()
        if os.path.exists(PROTO):
            target = os.path.join(self.build_lib, "raytree", "raytree.proto")
            os.makedirs(os.path.dirname(target), exist_ok=True)
            shutil.copyfile(PROTO, target)


setup(cmdclass={"build_py": BuildPy})
