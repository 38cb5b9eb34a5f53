"""`raytree stats --serve` under clients that never finish their request:
the threads it holds stay bounded by --serve-connections, each such
connection is closed after --serve-timeout, scrapes get through again,
even under a descriptor limit below the number of attackers, and each
failure is one line on stderr, never a traceback."""

import os
import re
import resource
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import pytest


def serve(daemon, *extra, nofile=None):
    def limit():
        if nofile is not None:
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))
    p = subprocess.Popen(
        [sys.executable, "-m", "raytree.cli", "--socket", daemon.socket,
         "stats", "--serve", "127.0.0.1:0", *extra],
        stderr=subprocess.PIPE, text=True, preexec_fn=limit)
    line = p.stderr.readline()
    m = re.search(r"http://([\d.]+):(\d+)/metrics", line)
    assert m, line
    return p, (m.group(1), int(m.group(2)))


def threads(p):
    return len(os.listdir(f"/proc/{p.pid}/task"))


def open_fds(p):
    return len(os.listdir(f"/proc/{p.pid}/fd"))


def attack(addr, n):
    """n connections that send half a request and never the rest (the
    ones the listen queue does not take are dropped at once)."""
    socks = []
    for _ in range(n):
        s = socket.socket()
        s.setblocking(False)
        s.connect_ex(addr)
        socks.append(s)
    time.sleep(0.2)
    for s in socks:
        try:
            s.send(b"GET /metrics HTTP/1.1\r\nHost: x\r\n")
        except OSError:
            pass
    return socks


def scrape(addr, timeout=30):
    url = f"http://{addr[0]}:{addr[1]}/metrics"
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.read().decode()


def scrape_soon(addr, within):
    """A scrape that succeeds within this many seconds, taking 503 busy
    for an answer to retry."""
    end = time.monotonic() + within
    while True:
        try:
            return scrape(addr, timeout=within)
        except urllib.error.HTTPError as e:
            assert e.code == 503
            if time.monotonic() > end:
                raise
            time.sleep(0.1)


def stop(p):
    p.terminate()
    p.wait(timeout=10)
    err = p.stderr.read()
    p.stderr.close()
    return err


@pytest.mark.parametrize("nofile", [None, 64])
def test_slow_clients_bounded_and_cut_off(daemon, nofile):
    p, addr = serve(daemon, "--serve-connections", "4", "--serve-timeout",
                    "1", nofile=nofile)
    socks = []
    try:
        assert "raytree_builds_total" in scrape(addr)
        idle_threads = threads(p)
        socks = attack(addr, 150)
        time.sleep(0.5)
        assert threads(p) <= idle_threads + 4, threads(p)
        assert open_fds(p) < 40, open_fds(p)
        # All slots busy: the rest were refused at once, and the 4 held
        # go after 1 s; then scrapes get through again.
        assert "raytree_builds_total" in scrape_soon(addr, 5)
        assert threads(p) <= idle_threads + 4
    finally:
        for s in socks:
            s.close()
        err = stop(p)
    assert "Traceback" not in err, err
    lines = [x for x in err.splitlines() if x.strip()]
    assert lines and all(x.startswith("raytree: ") for x in lines), err
    assert any("timed out" in x for x in lines), err
    assert any("--serve-connections are busy" in x for x in lines), err


def test_client_that_does_not_read_is_cut_off(daemon):
    """A failed write is one line, not a traceback."""
    p, addr = serve(daemon, "--serve-timeout", "1")
    try:
        for _ in range(20):  # ask, then hang up before the answer
            s = socket.create_connection(addr)
            s.sendall(b"GET /metrics HTTP/1.0\r\n\r\n")
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER,
                         b"\1\0\0\0\0\0\0\0")  # RST on close
            s.close()
        assert "raytree_builds_total" in scrape_soon(addr, 5)
    finally:
        err = stop(p)
    assert "Traceback" not in err, err


def test_dribbling_client_cut_off_at_the_deadline(daemon):
    """A request sent a byte at a time, each well inside the timeout, is
    still cut off when its whole time is up."""
    p, addr = serve(daemon, "--serve-timeout", "1")
    try:
        s = socket.create_connection(addr)
        t0 = time.monotonic()
        gone = False
        for ch in b"GET /metrics HTTP/1.0\r\nX-Slow: " + b"a" * 100:
            try:
                s.send(bytes([ch]))
            except OSError:
                gone = True
                break
            s.settimeout(0.3)
            try:
                if s.recv(1) == b"":
                    gone = True
                    break
            except socket.timeout:
                pass
            except OSError:
                gone = True
                break
        took = time.monotonic() - t0
        assert gone and took < 5, took
        s.close()
    finally:
        err = stop(p)
    assert "Traceback" not in err, err
