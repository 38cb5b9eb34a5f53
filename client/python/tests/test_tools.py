"""The command-line tools as a new user meets them: every one answers
--help and --version and refuses unknown flags; they agree on one default
socket; each gives up on a silent daemon after --timeout; the raytree CLI
takes its global options before or after the command; raytree-load fails
when it reaches nothing and has an open-loop mode; the Prometheus output
passes promtool; the plot shows every leaf's coherence."""

import glob
import json
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.request

import pytest

import raytree

from conftest import BUILD, ROOT, read_request, wait_hangup

C_TOOLS = ["raytree-example", "raytree-ping", "raytree-load", "raytree-ao",
           "bench_daemon"]


def tool(name):
    path = os.path.join(BUILD, name)
    if not os.path.exists(path):
        pytest.skip(f"{name} is not built (raytree-ao needs Embree)")
    return path


def run(*args, timeout=60, **kw):
    return subprocess.run(list(args), capture_output=True, text=True,
                          timeout=timeout, **kw)


def cli(*args, **kw):
    return run(sys.executable, "-m", "raytree.cli", *args, **kw)


def default_socket():
    with open(os.path.join(ROOT, "include", "raytree", "client.h")) as f:
        return re.search(r'#define RT_DEFAULT_SOCKET "([^"]+)"',
                         f.read()).group(1)


@pytest.mark.parametrize("name", C_TOOLS)
def test_c_tool_help_version_unknown(name):
    path = tool(name)
    t0 = time.monotonic()
    h = run(path, "--help", timeout=10)
    assert h.returncode == 0 and h.stdout.startswith("usage:"), h
    assert time.monotonic() - t0 < 5  # bench_daemon must not run the bench
    v = run(path, "--version", timeout=10)
    assert v.returncode == 0 and v.stdout.strip() == \
        f"{name} {raytree.__version__}"
    u = run(path, "--rayz", "5", timeout=10)
    assert u.returncode == 2 and "--rayz" in u.stderr, u
    if name != "bench_daemon":  # it talks to a daemon of its own
        assert default_socket() in h.stdout and "--timeout" in h.stdout


def test_cli_help_version_and_commands():
    h = cli("--help")
    assert h.returncode == 0
    for command in ("classify", "info", "stats"):
        assert command in h.stdout
    assert default_socket() in h.stdout and "--timeout" in h.stdout
    v = cli("--version")
    assert v.returncode == 0 and v.stdout.strip() == \
        f"raytree {raytree.__version__}"
    assert cli("stats", "--help").returncode == 0
    assert "--prometheus" in cli("stats", "--help").stdout
    u = cli("info", "--bogus")
    assert u.returncode == 2 and "--bogus" in u.stderr


def test_global_options_before_or_after_the_command(daemon):
    for args in (["--socket", daemon.socket, "info"],
                 ["info", "--socket", daemon.socket],
                 ["--timeout", "5", "info", "--socket", daemon.socket]):
        r = cli(*args)
        assert r.returncode == 0 and "device" in r.stdout, (args, r.stderr)
    r = cli("--socket", daemon.socket, "stats", "--prometheus")
    assert r.returncode == 0 and "raytree_builds_total" in r.stdout
    r = cli("--socket", daemon.socket, "--rays", "300", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["rays"] == 300
    r = cli("classify", "--rays", "0", "--socket", daemon.socket, "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["rays"] == 0


def test_one_default_socket_everywhere():
    path = default_socket()
    assert path == raytree.DEFAULT_SOCKET == "/run/raytree/raytree.sock"
    files = [os.path.join(ROOT, "deploy", "raytreed.service"),
             *glob.glob(os.path.join(ROOT, "docker", "*"))]
    seen = 0
    for name in files:
        with open(name) as f:
            for sock in re.findall(r"/run/[\w/.-]*\.sock", f.read()):
                assert sock == path, f"{name} uses {sock}"
                seen += 1
    assert seen >= 4


def silent(conn):
    """A daemon that takes a request and never answers."""
    read_request(conn)
    wait_hangup(conn)


@pytest.mark.parametrize("argv", [
    ["raytree-example", "--rays", "10"],
    ["raytree-ping"],
    ["raytree-load", "--connections", "1", "--requests", "1", "--rays", "10"],
    ["raytree-ao", "--size", "4", "--width", "8", "--height", "8", "--spp",
     "1", "--reps", "1"],
    ["cli", "info"],
])
def test_tools_time_out_on_a_silent_daemon(fake, argv):
    f = fake(silent)
    cmd = ([sys.executable, "-m", "raytree.cli"] if argv[0] == "cli"
           else [tool(argv[0])]) + argv[1:]
    t0 = time.monotonic()
    r = run(*cmd, "--socket", f.socket, "--timeout", "1", timeout=30)
    took = time.monotonic() - t0
    assert r.returncode == 1, r
    assert 0.9 < took < 10, took
    assert "IO" in r.stderr and "timeout" in r.stderr, r.stderr


def test_load_fails_when_it_reaches_nothing(tmp_path):
    r = run(tool("raytree-load"), "--socket", str(tmp_path / "none.sock"),
            "--duration", "1", "--json")
    assert r.returncode == 1
    assert json.loads(r.stdout)["requests"] == 0
    assert "no build was answered" in r.stderr


def load(daemon, *args):
    r = run(tool("raytree-load"), "--socket", daemon.socket, "--rays",
            "20000", "--distribution", "hemisphere", "--json", *args,
            timeout=120)
    assert r.returncode == 0, r
    return json.loads(r.stdout)


def test_load_report(daemon):
    s = load(daemon, "--connections", "2", "--inflight", "2", "--requests",
             "30")
    lat = s["latency_ms"]
    assert s["requests"] == 30 and s["wrong"] == 0 and s["errors"] == {}
    assert 0 < lat["min"] <= lat["p50"] <= lat["max"]
    assert lat["min"] <= lat["mean"] <= lat["max"] and lat["stdev"] >= 0
    assert sum(b["count"] for b in s["histogram_ms"]) == 30
    assert s["histogram_ms"][-1]["le"] == "inf"
    assert s["sent_bytes_per_s"] >= 24 * 20000 * s["requests_per_s"]
    assert s["received_bytes_per_s"] >= 4 * 20000 * s["requests_per_s"]
    text = run(tool("raytree-load"), "--socket", daemon.socket, "--rays",
               "2000", "--requests", "10").stdout
    assert "stdev" in text and "MB/s" in text and " ms " in text


def test_load_open_loop_counts_queueing(daemon):
    """A closed loop measures the capacity and the service time S. Open
    loop well under the capacity keeps its rate; far over it, requests
    queue, and latency from the scheduled send shows the wait (a closed
    loop would still report about S: coordinated omission). The machine is
    shared and noisy, so the margins are wide: 4x under, 10x over."""
    one = ("--connections", "1", "--inflight", "1")
    load(daemon, *one, "--requests", "20")  # warm the daemon's buffers
    closed = load(daemon, *one, "--requests", "60")
    capacity = closed["requests_per_s"]
    service = closed["latency_ms"]["p50"]
    slow = load(daemon, *one, "--rate", f"{capacity / 4:.3f}", "--duration",
                "2")
    assert slow["loop"] == "open" and closed["loop"] == "closed"
    assert slow["requests_per_s"] == pytest.approx(capacity / 4, rel=0.5)
    rate = capacity * 10
    fast = load(daemon, *one, "--rate", f"{rate:.3f}", "--duration", "1.5")
    assert fast["requests_per_s"] < 0.6 * rate, (capacity, fast)
    assert fast["latency_ms"]["p90"] > 5 * service, (service, fast)


def prom(daemon, *extra):
    r = cli("--socket", daemon.socket, "stats", *extra)
    assert r.returncode == 0, r.stderr
    return r.stdout


def promtool_check(text):
    promtool = shutil.which("promtool")
    assert promtool, "promtool is missing: make deps installs prometheus"
    r = subprocess.run([promtool, "check", "metrics"], input=text,
                       capture_output=True, text=True)
    assert r.returncode == 0 and not (r.stdout + r.stderr).strip(), \
        r.stdout + r.stderr


def test_prometheus_is_promtool_clean(daemon, client):
    import numpy as np
    o = np.zeros((10, 3))
    with pytest.raises(ValueError):
        client.build(o, o)  # INVALID_RAY: zero directions
    text = prom(daemon, "--prometheus")
    promtool_check(text)
    lines = text.splitlines()
    assert not any(re.match(r"raytree_error_\w+", l) for l in lines)
    bad = [l for l in lines
           if l.startswith('raytree_errors_total{code="INVALID_RAY"}')]
    assert len(bad) == 1 and int(bad[0].split()[1]) >= 1
    names = {l.split("{")[0].split()[0] for l in lines
             if not l.startswith("#")}
    assert "raytree_errors_total" in names and "raytree_errors" not in names
    assert {"raytree_received_bytes_total", "raytree_sent_bytes_total",
            "raytree_latency_seconds_sum", "raytree_latency_seconds_count",
            "raytree_connections_accepted_total"} <= names
    for l in lines:
        if l.startswith("# TYPE"):
            assert f"# HELP {l.split()[2]} " in text
    # The daemon reports its exact latency sum: no estimate from buckets.
    assert "estimated" not in text
    total = [l for l in lines if l.startswith("raytree_latency_seconds_sum")]
    assert len(total) == 1 and float(total[0].split()[1]) > 0


def test_stats_latency_sum_grows(client):
    import numpy as np
    before = client.stats()["latency_sum_ms"]
    o = np.random.default_rng(1).random((20000, 3)).astype("f4")
    client.build(o, o + 1)
    after = client.stats()["latency_sum_ms"]
    assert isinstance(after, float) and after > before >= 0


def test_openmetrics_parses(daemon):
    from prometheus_client.openmetrics.parser import \
        text_string_to_metric_families
    fams = {f.name: f for f in
            text_string_to_metric_families(prom(daemon, "--openmetrics"))}
    assert fams["raytree_connections_accepted"].type == "counter"
    assert fams["raytree_latency_seconds"].type == "histogram"
    assert any(s.labels.get("code") == "INVALID_ARGUMENT"
               for s in fams["raytree_errors"].samples)


def test_stats_serve(daemon):
    p = subprocess.Popen([sys.executable, "-m", "raytree.cli", "--socket",
                          daemon.socket, "stats", "--serve", "127.0.0.1:0"],
                         stderr=subprocess.PIPE, text=True)
    try:
        line = p.stderr.readline()
        url = re.search(r"(http://\S+/metrics)", line).group(1)
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.headers["Content-Type"].startswith("text/plain")
            body = r.read().decode()
        promtool_check(body)
        assert "raytree_builds_total" in body
    finally:
        p.terminate()
        p.wait(timeout=10)
        p.stderr.close()


def test_plot_shows_every_leaf(daemon, tmp_path):
    pytest.importorskip("matplotlib")
    png = tmp_path / "leaves.png"
    r = cli("--socket", daemon.socket, "--rays", "20000", "--distribution",
            "hemisphere", "--plot", str(png), "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    p = s["plotted"]
    assert p["leaves"] == s["leaves"] > 100
    assert p["size_histogram_leaves"] == s["leaves"]  # every leaf counted
    assert 0 < p["cone_histogram_leaves"] <= s["leaves"]
    assert p["legend_entries"] == p["leaves_drawn"] > 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_plot_labels_do_not_overlap():
    """docs/bench/error.png: no two depth labels overlap, and none covers a
    marker."""
    pytest.importorskip("matplotlib")
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "bench_plot", os.path.join(ROOT, "tests", "bench_plot.py"))
    bench_plot = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_plot)
    with open(os.path.join(ROOT, "docs", "bench", "error.json")) as f:
        fig = bench_plot.plot(json.load(f))
    renderer = fig.canvas.get_renderer()
    placed = 0
    for ax in fig.axes:
        boxes = [t.get_window_extent(renderer) for t in ax.texts]
        placed += len(boxes)
        for i, a in enumerate(boxes):
            for b in boxes[:i]:
                assert not a.overlaps(b), (ax.get_title(), a, b)
        for coll in ax.collections:  # the markers
            for x, y in ax.transData.transform(coll.get_offsets()):
                for a in boxes:
                    assert not a.shrunk(0.8, 0.8).contains(x, y)
    assert placed > 40  # most points keep their label
