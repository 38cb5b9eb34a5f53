"""Soak test of raytreed (make soak): mixed load with faults injected.

Starts the real daemon, runs well-behaved clients that build and check
trees for --seconds while fault injectors attack it the way an outside attack did
(malformed frames, slowloris, headers that declare huge frames, clients
killed mid-answer, clients that never read, connection floods, SIGHUP),
samples the daemon's resident memory every second, then stops it with
SIGTERM while builds are in flight. Writes report.json, report.txt and
rss.png to --out, and exits 1 when an answer was lost or wrong, the daemon
died, or it did not exit 0.

A lost answer is a request of a well-behaved client that got neither a tree
nor an Error frame. None is allowed: well-behaved clients are never closed
by the daemon, and at the SIGTERM every request read whole is answered
(docs/PROTOCOL.md, section 8); the requests the clients send after it are
the protocol's own exception and are counted apart ("after_signal").
"""
import argparse
import json
import os
import random
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np

import raytree

HEADER = struct.Struct("<4sHHIIQ")
MAX_QUEUED_OUTPUT = 64 << 20
MAX_OUTPUT_BYTES = 256 << 20


def frame(mtype, meta=b"", data=b"", rid=1, magic=b"RTRE", version=1,
          data_len=None):
    n = len(data) if data_len is None else data_len
    return HEADER.pack(magic, version, mtype, rid, len(meta), n) + meta + data


def rays(n, rng):
    o = rng.uniform(-10, 10, (n, 3)).astype(np.float32)
    d = rng.normal(size=(n, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d


def tree_ok(t, n):
    perm = np.asarray(t.perm)
    if perm.shape[0] != n or not np.array_equal(np.sort(perm), np.arange(n)):
        return False
    leaves = np.asarray(t.leaves)
    return int(np.asarray(t.count)[leaves].sum()) == n


class Tally:
    def __init__(self):
        self.lock = threading.Lock()
        self.v = {}

    def add(self, key, n=1):
        with self.lock:
            self.v[key] = self.v.get(key, 0) + n


class Soak:
    def __init__(self, args):
        self.args = args
        self.sock = os.path.join(args.out, "rt.sock")
        self.stop = threading.Event()
        self.served = Tally()
        self.faults = Tally()
        self.rss = []
        self.daemon = None

    # -- the daemon ------------------------------------------------------
    def start(self):
        os.makedirs(self.args.out, exist_ok=True)
        if os.path.exists(self.sock):
            os.unlink(self.sock)
        self.log = open(os.path.join(self.args.out, "raytreed.log"), "w")
        cmd = [os.path.join(self.args.build, "raytreed"), "--socket",
               self.sock, "--max-queued-output", str(MAX_QUEUED_OUTPUT),
               "--max-output-bytes", str(MAX_OUTPUT_BYTES), "--frame-timeout", "5",
               "--slow-timeout", "5", "--max-connections", "128",
               "--max-frame-bytes", str(24 * 400000 + (1 << 20))]
        self.daemon = subprocess.Popen(cmd, stderr=self.log)
        t0 = time.time()
        while time.time() - t0 < 120:
            with open(self.log.name) as f:
                if "raytreed: ready" in f.read():
                    return
            if self.daemon.poll() is not None:
                sys.exit("raytreed exited before ready")
            time.sleep(0.05)
        sys.exit("raytreed did not get ready")

    def sample_rss(self):
        t0 = time.time()
        while not self.stop.is_set() and self.daemon.poll() is None:
            try:
                with open(f"/proc/{self.daemon.pid}/status") as f:
                    kb = {l.split(":")[0]: int(l.split()[1]) for l in f
                          if l.startswith(("VmRSS", "VmHWM"))}
                self.rss.append((time.time() - t0, kb["VmRSS"] / 1024))
            except (OSError, KeyError, ValueError):
                pass
            time.sleep(1)

    # -- well-behaved clients ---------------------------------------------
    def worker(self, seed):
        rng = np.random.default_rng(seed)
        c = None
        while not self.stop.is_set():
            if c is None:
                c = raytree.Client(socket=self.sock, timeout=120)
            # Not 0 rays: the Python client cannot send an empty batch yet.
            n = int(rng.choice([1, 1000, 20000, 100000]))
            depth = int(rng.integers(1, 4))
            batches = [rays(n, rng) for _ in range(depth)]
            leaf = int(rng.choice([1, 8, 64]))
            sent = 0
            try:
                for o, d in batches:
                    c.send_build(o, d, leaf_size=leaf)
                    sent += 1
                while sent:
                    try:
                        t = c.recv_tree()
                        self.served.add("trees")
                        if not tree_ok(t, n):
                            self.served.add("wrong")
                    except raytree.RaytreeError as e:
                        if e.code == "IO":
                            raise
                        self.served.add("error_" + e.code)
                    sent -= 1
                self.served.add("requests", depth)
            except raytree.RaytreeError as e:
                self.served.add("lost", sent)
                self.served.add("lost_" + e.code)
                c.close()
                c = None
            except Exception as e:  # a bug of the soak or the client
                self.served.add("client_exceptions")
                print(f"soak: worker {seed}: {e!r}", file=sys.stderr)
                c.close()
                c = None
        if c is not None:
            c.close()

    # -- faults ------------------------------------------------------------
    def raw(self):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(10)
        s.connect(self.sock)
        return s

    def drain(self, s, secs=2.0):
        s.settimeout(secs)
        try:
            while s.recv(65536):
                pass
        except OSError:
            pass
        s.close()

    def fault_bad_frame(self, rng):
        bad = [
            frame(8, magic=b"XXXX"), frame(8, version=7),
            frame(1, b"\x08\x02\x12\x02\x18\x02", bytes(48)),  # uv_bounds 2
            frame(1, b"\x08\x02\x12\x02\x20\x07", bytes(48)),  # invalid 7
            frame(1, bytes(rng.integers(0, 256, 9, dtype=np.uint8)), b""),
            frame(1, b"\x08\x0a", bytes(47)), frame(2), frame(77),
            frame(1, b"\x08\x02", data_len=1 << 62),
            frame(1, b"\x08\x64", bytes(100))[:60],  # truncated, then closed
        ]
        s = self.raw()
        s.sendall(bad[int(rng.integers(len(bad)))])
        self.drain(s)

    def fault_slowloris(self, rng):
        s = self.raw()
        data = frame(1, b"\x08\x02", bytes(48))
        try:
            for b in data:
                if self.stop.is_set():
                    break
                s.send(bytes([b]))
                time.sleep(1)
        except OSError:
            pass
        s.close()

    def fault_header_hog(self, rng):
        socks = []
        for _ in range(5):
            s = self.raw()
            s.sendall(HEADER.pack(b"RTRE", 1, 1, 1, 2, 24 * 400000))
            socks.append(s)
        time.sleep(10)
        for s in socks:
            s.close()

    def fault_killed_mid_answer(self, rng):
        c = raytree.Client(socket=self.sock, timeout=30)
        o, d = rays(200000, rng)
        c.send_build(o, d, leaf_size=1, want=("nodes", "leaves",
                                               "node_bounds"))
        try:
            c._sock.recv(1000)
        except OSError:
            pass
        c.close()

    def fault_never_reads(self, rng):
        c = raytree.Client(socket=self.sock, timeout=2)
        o, d = rays(300000, rng)
        try:
            for _ in range(8):
                c.send_build(o, d, leaf_size=1,
                             want=("nodes", "leaves", "node_bounds"))
        except raytree.RaytreeError:
            pass  # the daemon stopped reading: the point of the fault
        time.sleep(8)
        c.close()

    def fault_flood(self, rng):
        socks = []
        for _ in range(40):
            try:
                socks.append(self.raw())
            except OSError:
                break
        for s in socks:
            s.close()

    def fault_sighup(self, rng):
        self.daemon.send_signal(signal.SIGHUP)

    def injector(self, seed):
        rng = np.random.default_rng(seed)
        kinds = [k for k in dir(self) if k.startswith("fault_")]
        threads = []
        while not self.stop.is_set():
            kind = kinds[int(rng.integers(len(kinds)))]
            sub = np.random.default_rng(int(rng.integers(1 << 30)))
            th = threading.Thread(target=self.run_fault, args=(kind, sub))
            th.start()
            threads.append(th)
            self.stop.wait(float(rng.uniform(0.3, 2.0)))
        for th in threads:
            th.join()

    def run_fault(self, kind, rng):
        self.faults.add(kind[len("fault_"):])
        try:
            getattr(self, kind)(rng)
        except (OSError, raytree.RaytreeError):
            pass  # a fault may be refused or cut off: that is its purpose

    # -- the end -----------------------------------------------------------
    def shutdown(self, rng):
        """SIGTERM with builds read whole: each must be answered."""
        clients = [raytree.Client(socket=self.sock, timeout=120)
                   for _ in range(3)]
        n = 100000
        batches = [rays(n, rng) for _ in range(3)]
        with raytree.Client(socket=self.sock) as s:
            before = s.stats()["counters"]["requests"]
        for c, (o, d) in zip(clients, batches):
            c.send_build(o, d)
            c.send_build(o, d)
        # Each poll is a request too: count them out.
        t0, polls = time.time(), 0
        with raytree.Client(socket=self.sock) as s:
            while time.time() - t0 < 30:
                polls += 1
                if s.stats()["counters"]["requests"] - before - polls >= 6:
                    break
                time.sleep(0.01)
        self.daemon.send_signal(signal.SIGTERM)
        answered = 0
        for c in clients:
            for _ in range(2):
                try:
                    t = c.recv_tree()
                    answered += 1
                    if not tree_ok(t, n):
                        self.served.add("wrong")
                except raytree.RaytreeError:
                    self.served.add("lost")
            c.close()
        self.served.add("shutdown_answered", answered)
        try:
            return self.daemon.wait(60)
        except subprocess.TimeoutExpired:
            self.daemon.kill()
            return -9

    def run(self):
        self.start()
        sampler = threading.Thread(target=self.sample_rss)
        sampler.start()
        workers = [threading.Thread(target=self.worker, args=(i,))
                   for i in range(self.args.workers)]
        inj = threading.Thread(target=self.injector, args=(1234,))
        for th in workers + [inj]:
            th.start()
        deadline = time.time() + self.args.seconds
        died = False
        while time.time() < deadline:
            if self.daemon.poll() is not None:
                died = True
                break
            time.sleep(0.5)
        self.stop.set()
        for th in workers + [inj]:
            th.join()
        status = self.daemon.poll()
        if status is None:
            status = self.shutdown(np.random.default_rng(99))
        sampler.join()
        return self.report(status, died)

    def report(self, status, died):
        v = self.served.v
        peak = max((m for _, m in self.rss), default=0)
        rep = {
            "seconds": self.args.seconds,
            "requests_served": v.get("trees", 0) + sum(
                n for k, n in v.items() if k.startswith("error_")),
            "trees": v.get("trees", 0),
            "refused": {k[6:]: n for k, n in v.items()
                        if k.startswith("error_")},
            "wrong": v.get("wrong", 0),
            "lost": v.get("lost", 0),
            "lost_by_code": {k[5:]: n for k, n in v.items()
                             if k.startswith("lost_")},
            "shutdown_answered": v.get("shutdown_answered", 0),
            "faults": dict(self.faults.v),
            "rss_mib": {"first": self.rss[0][1] if self.rss else 0,
                        "peak": peak,
                        "last": self.rss[-1][1] if self.rss else 0},
            "daemon_died": died,
            "exit_status": status,
        }
        rep["client_exceptions"] = v.get("client_exceptions", 0)
        ok = (not died and status == 0 and rep["lost"] == 0 and
              rep["wrong"] == 0 and rep["trees"] > 0 and
              rep["client_exceptions"] == 0)
        rep["ok"] = ok
        with open(os.path.join(self.args.out, "report.json"), "w") as f:
            json.dump(rep, f, indent=1)
        with open(os.path.join(self.args.out, "report.txt"), "w") as f:
            for k, val in rep.items():
                f.write(f"{k}: {val}\n")
        with open(os.path.join(self.args.out, "rss.csv"), "w") as f:
            f.write("seconds,rss_mib\n")
            for t, m in self.rss:
                f.write(f"{t:.1f},{m:.1f}\n")
        self.plot()
        print(json.dumps(rep, indent=1))
        return 0 if ok else 1

    def plot(self):
        try:
            import matplotlib
            matplotlib.use("Agg")
            import matplotlib.pyplot as plt
        except ImportError:
            print("soak: matplotlib is missing: no rss.png")
            return
        fig, ax = plt.subplots(figsize=(8, 4))
        ax.plot([t for t, _ in self.rss], [m for _, m in self.rss],
                label="raytreed resident memory")
        base = self.rss[0][1] if self.rss else 0
        ax.axhline(base + MAX_QUEUED_OUTPUT / 2**20, color="gray", ls=":",
                   label="first sample + --max-queued-output (one client)")
        ax.axhline(base + MAX_OUTPUT_BYTES / 2**20, color="gray", ls="--",
                   label="first sample + --max-output-bytes (all clients)")
        # The biggest build a fault sends: 300K rays, leaf_size 1, node
        # bounds, at the daemon's own estimate (rt_build_work_bytes).
        n = 300000
        work = 96 * n + (6 + 2 * n) * 190 + (1 << 20)
        ax.axhline(base + (MAX_OUTPUT_BYTES + work) / 2**20, color="black",
                   ls="--", label="... + one build's working set")
        ax.set_xlabel("seconds")
        ax.set_ylabel("MiB")
        ax.set_title(f"raytreed under {self.args.seconds:g} s of mixed load "
                     "and faults")
        ax.legend(loc="upper left")
        fig.tight_layout()
        fig.savefig(os.path.join(self.args.out, "rss.png"), dpi=100)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--build", default="build")
    p.add_argument("--seconds", type=float, default=600)
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--out", default="build/soak")
    sys.exit(Soak(p.parse_args()).run())


if __name__ == "__main__":
    main()
