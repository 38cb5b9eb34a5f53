"""The daemon's Stats as Prometheus and OpenMetrics text, and a small
bounded HTTP server of /metrics (`raytree stats --serve`): at most a few
scrapes at a time, each with a deadline, one log line a failure."""

from __future__ import annotations

import io
import socket
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Callable, Dict, List, Tuple

from ._errors import RaytreeError


_ERROR_CODES = {"error_device": "DEVICE_ERROR"}
_COUNTERS = {
    "connections_accepted": ("raytree_connections_accepted_total", None,
                             "Connections accepted."),
    "connections_closed": ("raytree_connections_closed_total", None,
                           "Connections closed, for any reason."),
    "requests": ("raytree_requests_total", None, "Request frames read whole."),
    "builds": ("raytree_builds_total", None,
               "Build requests answered with a tree."),
    "rays": ("raytree_rays_total", None, "Rays in the builds answered."),
    "clients_gone": ("raytree_answers_dropped_total", None,
                     "Answers dropped because the client left first."),
    "read_paused": ("raytree_read_pauses_total", None,
                    "Times a connection hit a backpressure mark."),
    "bytes_in": ("raytree_received_bytes_total", None,
                 "Bytes read from clients."),
    "bytes_out": ("raytree_sent_bytes_total", None,
                  "Bytes written to clients."),
}
_FAMILIES = {  # prefix of the daemon's name: metric, label, help
    "error_": ("raytree_errors_total", "code",
               "Error answers by code (INVALID_RAY, BUSY, ...)."),
    "limit_": ("raytree_limit_refusals_total", "limit",
               "Requests or connections refused by a limit (--max-rays, "
               "--queue-depth, ...)."),
    "closed_": ("raytree_forced_closes_total", "reason",
                "Connections the daemon closed itself: idle, slow, "
                "protocol."),
}


def _label(value: str) -> str:
    return value.replace("\\", "\\\\").replace('"', '\\"').replace("\n",
                                                                    "\\n")


def metrics(s: Dict, info: Dict) -> List[Tuple[str, str, str, List[Tuple[
        str, str, float]]]]:
    """The stats as metric families: (name, type, help, samples), each
    sample (suffix, labels, value)."""
    fams: Dict[str, Tuple[str, str, str, List]] = {}

    def add(name, typ, help_, suffix, labels, value):
        fams.setdefault(name, (name, typ, help_, []))[3].append(
            (suffix, labels, value))

    counters = dict(s["counters"])
    errors_total = counters.pop("errors", None)
    by_code = 0
    for name, value in counters.items():
        if name in _COUNTERS:
            metric, _, help_ = _COUNTERS[name]
            add(metric[:-len("_total")], "counter", help_, "_total", "", value)
            continue
        for prefix, (metric, label, help_) in _FAMILIES.items():
            if name.startswith(prefix):
                key = name[len(prefix):]
                if prefix == "error_":
                    key = _ERROR_CODES.get(name, key.upper())
                    by_code += value
                add(metric[:-len("_total")], "counter", help_, "_total",
                    f'{label}="{_label(key)}"', value)
                break
        else:
            add(f"raytree_{name}", "counter", f"The daemon's counter {name}.",
                "_total", "", value)
    if errors_total is not None and errors_total > by_code:
        # Codes the daemon counts only in its total (OUT_OF_MEMORY, ...).
        add("raytree_errors", "counter", _FAMILIES["error_"][2], "_total",
            'code="OTHER"', errors_total - by_code)
    add("raytree_queue_depth", "gauge", "Builds waiting for or running on "
        "the device.", "", "", s["queue_depth"])
    add("raytree_open_connections", "gauge", "Connections open now.", "", "",
        s["connections"])
    add("raytree_uptime_seconds", "gauge", "Seconds since the daemon "
        "started.", "", "", s["uptime_s"])
    bounds = [b / 1e3 for b in s["latency_bounds_ms"]]
    counts = s["latency_counts"]
    if s.get("latency_sum_ms") is not None:
        est, latency_sum = "", s["latency_sum_ms"] / 1e3
    else:
        # The daemon reports buckets only: _sum from each bucket's middle
        # (the last bound for the overflow bucket) until it reports its sum.
        mids = [(lo + hi) / 2 for lo, hi in zip([0.0] + bounds, bounds)]
        latency_sum = sum(m * n for m, n in zip(mids + bounds[-1:], counts))
        est = " _sum is estimated from the bucket middles."
    hist_help = ("Build latency on the daemon, from a whole request to its "
                 f"answer queued.{est}")
    total = 0
    for le, n in zip([repr(b) for b in bounds] + ["+Inf"], counts):
        total += n
        add("raytree_latency_seconds", "histogram", hist_help, "_bucket",
            f'le="{le}"', total)
    add("raytree_latency_seconds", "histogram", hist_help, "_sum", "",
        latency_sum)
    add("raytree_latency_seconds", "histogram", hist_help, "_count", "",
        total)
    add("raytree_info", "gauge", "The daemon's version and device; always "
        "1.", "", f'version="{_label(info["version"])}",device='
        f'"{_label(info["device_name"])}",device_type='
        f'"{_label(info["device_type"])}"', 1)
    return list(fams.values())


def _number(v: float) -> str:
    return repr(float(v)) if isinstance(v, float) else str(v)


def prometheus(s: Dict, info: Dict, openmetrics: bool = False) -> str:
    """The stats in the Prometheus text format (version 0.0.4, which
    node exporter's textfile collector and `promtool check metrics` read),
    or in OpenMetrics 1.0 (family names without _total, ending in # EOF)."""
    lines = []
    for name, typ, help_, samples in metrics(s, info):
        family = name if openmetrics or typ != "counter" else name + "_total"
        lines += [f"# HELP {family} {help_}", f"# TYPE {family} {typ}"]
        for suffix, labels, value in samples:
            lab = f"{{{labels}}}" if labels else ""
            lines.append(f"{name}{suffix}{lab} {_number(value)}")
    if openmetrics:
        lines.append("# EOF")
    return "\n".join(lines) + "\n"


class _Deadline(io.RawIOBase):
    """The reading side of one HTTP connection: every read waits at most
    until the connection's deadline, so a client that sends its request a
    byte at a time cannot hold a handler past it either."""

    def __init__(self, sock: socket.socket, deadline: float):
        super().__init__()
        self.sock, self.deadline = sock, deadline

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise socket.timeout("the request took too long")
        self.sock.settimeout(left)
        return self.sock.recv_into(b)


class _MetricsServer(ThreadingHTTPServer):
    """ThreadingHTTPServer with at most ``workers`` connections served at
    a time, each given ``timeout`` seconds from accept to the last byte of
    its answer; a connection that comes while all are busy is answered 503
    at once and closed (so a burst of slow clients costs no more than one
    timeout: none of them waits for a turn). One line on stderr for each
    connection that fails, never a traceback."""

    daemon_threads = True
    block_on_close = False
    request_queue_size = 64

    def __init__(self, address: Tuple[str, int], handler: Any,
                 workers: int, timeout: float):
        self.workers = workers
        self.slots = threading.BoundedSemaphore(workers)
        super().__init__(address, handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self.slots.acquire(blocking=False):
            try:
                request.setblocking(False)
                request.send(_BUSY)
            except OSError:
                pass
            self.shutdown_request(request)
            _log(f"{_peer(client_address)}: refused 503, all "
                 f"{self.workers} --serve-connections are busy")
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self.slots.release()
            raise

    def process_request_thread(self, request: Any,
                               client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.slots.release()

    def handle_error(self, request: Any, client_address: Any) -> None:
        e = sys.exc_info()[1]
        what = "timed out" if isinstance(e, socket.timeout) else \
            f"{type(e).__name__}: {e}"
        _log(f"{_peer(client_address)}: {what}")


_BUSY = (b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: text/plain\r\n"
         b"Content-Length: 5\r\nConnection: close\r\n\r\nbusy\n")


def _log(line: str) -> None:
    try:
        print(f"raytree: {line}", file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass  # stderr gone: nothing to tell


def _peer(address: Any) -> str:
    if isinstance(address, tuple) and len(address) >= 2:
        return f"{address[0]}:{address[1]}"
    return str(address)


def serve_metrics(connect: Callable[[float], Any], host: str, port: int,
                  connections: int, limit: float) -> int:
    """Serves /metrics on host:port over HTTP: each scrape asks the daemon
    afresh, through connect(timeout) (a Client). At most `connections`
    scrapes at a time, each cut off after `limit` seconds."""

    class Handler(BaseHTTPRequestHandler):
        def setup(self) -> None:
            self.deadline = time.monotonic() + limit
            self.connection = self.request
            self.connection.settimeout(limit)
            self.rfile = io.BufferedReader(_Deadline(self.connection,
                                                     self.deadline))
            self.wfile = self  # writes go through write() below

        def write(self, data: bytes) -> int:
            left = self.deadline - time.monotonic()
            if left <= 0:
                raise socket.timeout("the answer took too long")
            self.connection.settimeout(left)
            self.connection.sendall(data)
            return len(data)

        def flush(self) -> None:
            pass

        def finish(self) -> None:
            self.rfile.close()

        def do_GET(self):  # noqa: N802 (the http.server name)
            if self.path.split("?")[0] != "/metrics":
                self.send_error(404, "only /metrics is here")
                return
            try:
                left = self.deadline - time.monotonic()
                with connect(max(left, 0.001)) as c:
                    body = prometheus(c.stats(), c.info()).encode()
            except RaytreeError as e:
                self.send_error(503, f"raytreed: {e.code}: {e.message}")
                return
            self.send_response(200)
            self.send_header("Content-Type",
                             "text/plain; version=0.0.4; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.write(body)

        def log_request(self, code: Any = "-", size: Any = "-") -> None:
            pass  # quiet: scrapes are frequent

        def log_message(self, fmt: str, *a: Any) -> None:
            # Only failures come here (a bad or timed-out request, an
            # error answered): one line each.
            _log(f"{_peer(self.client_address)}: {fmt % a}")

    server = _MetricsServer((host, port), Handler, connections, limit)
    h, p = server.server_address[:2]
    print(f"raytree: serving http://{h}:{p}/metrics", file=sys.stderr,
          flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0
