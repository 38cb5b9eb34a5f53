"""The Python client's tables against the C headers they copy: message
types (RT_MSG_MAP, proto/frame.h), error codes (RT_ERROR_MAP,
include/raytree/error.h) and the tree's arrays (RT_TREE_ARRAY_MAP,
include/raytree/tree.h). A change on one side alone fails here."""

import os
import re

from raytree import _client, _errors

from conftest import ROOT


def macro(path, name):
    """The XX(...) entries of X-macro `name` in the C header at path, as
    lists of their comma-separated arguments."""
    text = open(os.path.join(ROOT, path)).read()
    start = text.index("#define %s(XX" % name)
    body = []
    for line in text[start:].split("\n")[1:]:
        body.append(re.sub(r"/\*.*?\*/", "", line))
        if not line.rstrip().endswith("\\"):
            break
    joined = " ".join(body).replace("\\", " ")
    return [[a.strip() for a in args.split(",")]
            for args in re.findall(r"XX\(([^()]*(?:\([^()]*\)[^()]*)*)\)",
                                   joined)]


def test_message_types_match():
    entries = macro("proto/frame.h", "RT_MSG_MAP")
    assert len(entries) >= 14
    for name, number, kind in entries:
        assert getattr(_client, name) == int(number), name
        assert kind in ("REQUEST", "ANSWER")


def test_error_codes_match():
    codes = {e[1].strip('"') for e in
             macro("include/raytree/error.h", "RT_ERROR_TABLE")
             if len(e) == 3}
    assert {"INVALID_RAY", "BUSY", "PROTOCOL", "IO"} <= codes
    for code in _errors._KINDS:
        assert code in codes, code


def test_tree_arrays_match():
    entries = macro("include/raytree/tree.h", "RT_TREE_ARRAY_MAP")
    c_arrays = {name: (dtype.strip('"'), count, per)
                for name, _, dtype, count, per, _ in entries}
    assert set(c_arrays) == set(_client.ARRAYS)
    for name, (dtype, count, per) in c_arrays.items():
        want_per = 10 if per == "2 * RT_DIMS" else int(per)
        assert _client.ARRAYS[name] == (dtype, count, want_per), name


def test_distributions_are_the_c_generators(tmp_path):
    """The Python package's distributions are the C tools' (client/rays):
    the same rays, bit for bit, under the same names."""
    import subprocess

    import numpy as np

    from raytree.rays import DISTRIBUTIONS, generate

    from conftest import BUILD
    n = 10007
    for name in DISTRIBUTIONS:
        path = tmp_path / f"{name}.bin"
        subprocess.run([os.path.join(BUILD, "raytree-classify"), "--rays",
                        str(n), "--distribution", name, "--dump-rays",
                        str(path)], check=True)
        c = np.fromfile(path, np.float32)
        o, d = generate(name, n, seed=1)
        assert c[:3 * n].tobytes() == o.tobytes(), name
        assert c[3 * n:].tobytes() == d.tobytes(), name
