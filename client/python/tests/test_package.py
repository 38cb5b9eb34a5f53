"""The package as a user installs it: the wheel `make` builds the standard
way (python -m build: an sdist, then a wheel from it) imports from outside
the checkout, carries the schema of proto/raytree.proto and py.typed, and
says it is MIT-licensed; building it wrote nothing into the checkout."""

import filecmp
import glob
import os
import re
import zipfile
from importlib import metadata

import raytree

from conftest import BUILD, ROOT


def test_imported_from_the_installed_wheel():
    here = os.path.dirname(os.path.abspath(raytree.__file__))
    assert "site-packages" in here
    assert not here.startswith(os.path.join(ROOT, "client"))


def test_shipped_schema_is_the_projects():
    shipped = os.path.join(os.path.dirname(raytree.__file__), "raytree.proto")
    assert filecmp.cmp(shipped, os.path.join(ROOT, "proto", "raytree.proto"),
                       shallow=False)


def test_wheel_from_the_sdist_holds_schema_license_and_marker():
    wheels = glob.glob(os.path.join(BUILD, "dist", "raytree-*.whl"))
    assert len(wheels) == 1, wheels
    names = zipfile.ZipFile(wheels[0]).namelist()
    assert "raytree/raytree.proto" in names and "raytree/py.typed" in names
    assert any(n.endswith("licenses/LICENSE") for n in names)
    assert glob.glob(os.path.join(BUILD, "dist", "raytree-*.tar.gz"))


def test_metadata():
    m = metadata.metadata("raytree")
    assert m["License-Expression"] == "MIT"
    assert "raytree authors" in m["Author"] + (m["Author-email"] or "")
    assert any(u.startswith("Homepage, https://") for u in
               m.get_all("Project-URL"))
    assert m["Version"] == raytree.__version__
    with open(os.path.join(ROOT, "LICENSE")) as f:
        assert f.readline().strip() == "MIT License"


def test_versions_agree():
    with open(os.path.join(ROOT, "include", "raytree", "version.h")) as f:
        c = re.search(r'#define RT_VERSION "([^"]+)"', f.read()).group(1)
    assert raytree.__version__ == c


def test_py_typed():
    assert os.path.exists(os.path.join(os.path.dirname(raytree.__file__),
                                       "py.typed"))


def test_build_wrote_nothing_into_the_checkout():
    py = os.path.join(ROOT, "client", "python")
    assert not os.path.exists(os.path.join(py, "build"))
    assert not glob.glob(os.path.join(py, "*.egg-info"))
    assert not os.path.exists(os.path.join(py, "raytree", "raytree.proto"))


def test_pip_install_from_the_checkout_writes_nothing_there(tmp_path):
    """`pip install ./client/python` builds in place; its build files must
    go elsewhere. (pip wheel is the same build without installing.)"""
    import subprocess
    import sys
    py = os.path.join(ROOT, "client", "python")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "--disable-pip-version-check", "-w", str(tmp_path), py],
                   check=True, capture_output=True, cwd=str(tmp_path))
    wheel = glob.glob(str(tmp_path / "raytree-*.whl"))
    assert len(wheel) == 1
    assert "raytree/raytree.proto" in zipfile.ZipFile(wheel[0]).namelist()
    test_build_wrote_nothing_into_the_checkout()
