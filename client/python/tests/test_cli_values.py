"""Every bad value given to the raytree CLI ends in one error line and exit
status 2, argparse's way, never a traceback: timeouts that are no finite
number of seconds, ports past 65535, ray counts past what the daemon takes
(checked against its Info before a ray is made). Client(timeout=inf) is
refused too."""

import math
import subprocess
import sys

import pytest

import raytree

from conftest import Daemon


def cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "raytree.cli", *args],
                          capture_output=True, text=True, timeout=timeout)


def refused_by_argparse(r, words):
    assert r.returncode == 2, r
    assert "Traceback" not in r.stderr, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("raytree") and "error:" in last, r.stderr
    assert words in last, r.stderr


@pytest.mark.parametrize("args,words", [
    (["--timeout", "inf", "info"], "argument --timeout"),
    (["--timeout", "nan", "info"], "argument --timeout"),
    (["--timeout", "1e300", "info"], "argument --timeout"),
    (["--timeout", "-1", "info"], "argument --timeout"),
    (["--timeout", "soon", "info"], "argument --timeout"),
    (["stats", "--serve", "127.0.0.1:99999"], "argument --serve"),
    (["stats", "--serve", "127.0.0.1:-1"], "argument --serve"),
    (["stats", "--serve", "localhost"], "argument --serve"),
    (["stats", "--serve", ":1", "--serve-timeout", "inf"],
     "argument --serve-timeout"),
    (["stats", "--serve", ":1", "--serve-connections", "0"],
     "argument --serve-connections"),
    (["--tcp", "127.0.0.1:0", "info"], "argument --tcp"),
    (["--tcp", "127.0.0.1:65536", "info"], "argument --tcp"),
    (["classify", "--rays", "99999999999"], "argument --rays"),
    (["classify", "--rays", "-5"], "argument --rays"),
    (["classify", "--rays", "1e6"], "argument --rays"),
    (["classify", "--leaf-size", "0"], "argument --leaf-size"),
    (["classify", "--leaf-size", "4294967296"], "argument --leaf-size"),
    (["classify", "--max-depth", "12"], "argument --max-depth"),
])
def test_bad_values_exit_2(args, words):
    refused_by_argparse(cli("--socket", "/nonexistent/rt.sock", *args),
                        words)


@pytest.fixture(scope="module")
def small_daemon():
    d = Daemon("--max-rays", "1000", "--warm-rays", "1000")
    yield d
    d.stop()
    d.close()


def test_rays_over_the_daemons_max_rays(small_daemon):
    """--rays is checked against the daemon's max_rays before any ray is
    generated: 2^32 - 1 rays (100 GB) end in a line, not a MemoryError."""
    for n in ("1001", str(2**32 - 1)):
        r = cli("--socket", small_daemon.socket, "classify", "--rays", n)
        refused_by_argparse(r, f"{n} rays are more than this raytreed takes "
                               "(max_rays 1000)")
    r = cli("--socket", small_daemon.socket, "classify", "--rays", "1000",
            "--json")
    assert r.returncode == 0, r.stderr


def test_file_over_the_daemons_max_rays(small_daemon, tmp_path):
    import numpy as np
    path = tmp_path / "rays.npy"
    a = np.ones((1001, 6), "<f4")
    np.save(path, a)
    r = cli("--socket", small_daemon.socket, "classify", str(path))
    refused_by_argparse(r, "1001 rays are more than this raytreed takes")


@pytest.mark.parametrize("timeout", [math.inf, math.nan, 1e300, -1, 0,
                                     "5", True])
def test_client_timeout_refused(small_daemon, timeout):
    with pytest.raises(raytree.InvalidRequestError) as e:
        raytree.Client(socket=small_daemon.socket, timeout=timeout)
    assert "timeout must be seconds" in e.value.message


def test_client_timeout_large_accepted(small_daemon):
    with raytree.Client(socket=small_daemon.socket, timeout=2e6) as c:
        assert c.ping(b"x") == b"x"
