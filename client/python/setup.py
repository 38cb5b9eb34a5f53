"""Carries the project's one schema, proto/raytree.proto, and its LICENSE
into the package when it is built, so that an installed package decodes
with the schema of the tree it was built from, and so that an sdist (which
has no ../../proto) still builds a wheel that imports: the sdist gets the
copies, and the wheel built from it finds them in place. Build files go to
a temporary directory, never into the checkout."""

import atexit
import os
import shutil
import tempfile

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = os.path.dirname(os.path.abspath(__file__))
TOP = os.path.join(HERE, "..", "..")
PROTO = os.path.join(TOP, "proto", "raytree.proto")
LICENSE = os.path.join(TOP, "LICENSE")
SCRATCH = tempfile.mkdtemp(prefix="raytree-setup-")
atexit.register(shutil.rmtree, SCRATCH, True)


class BuildPy(build_py):
    def run(self):
        super().run()
        if os.path.exists(PROTO):  # from a checkout; an sdist has its copy
            target = os.path.join(self.build_lib, "raytree", "raytree.proto")
            os.makedirs(os.path.dirname(target), exist_ok=True)
            shutil.copyfile(PROTO, target)


class Sdist(sdist):
    def make_release_tree(self, base_dir, files):
        super().make_release_tree(base_dir, files)
        for src, dst in ((PROTO, os.path.join("raytree", "raytree.proto")),
                         (LICENSE, "LICENSE")):
            if os.path.exists(src):
                target = os.path.join(base_dir, dst)
                if os.path.exists(target):
                    os.unlink(target)  # perhaps a hard link to the source
                shutil.copyfile(src, target)


setup(
    cmdclass={"build_py": BuildPy, "sdist": Sdist},
    options={"egg_info": {"egg_base": SCRATCH},
             "build": {"build_base": os.path.join(SCRATCH, "build")}},
)
