"""The `raytree` console script.

    raytree [GLOBAL] [classify] [RAYS.npy|RAYS.npz] [--rays N]
            [--distribution NAME] [--leaf-size N] [--max-depth D]
            [--uv-bounds tight|full] [--invalid reject|separate]
            [--leaf-order key|index]
            [--node-bounds] [--plot OUT.png] [--json]
    raytree [GLOBAL] info
    raytree [GLOBAL] stats [--prometheus | --openmetrics | --serve [HOST:]PORT]

GLOBAL options (--socket PATH, --tcp [HOST:]PORT, --timeout SECONDS) go
before or after the command, as git's do. Without a command, classify.

A .npy file holds an (n, 6) array (origins, then directions, per row); a
.npz file holds `origins` and `directions`, each (n, 3). Without a file the
rays come from a generated distribution.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from . import __version__, exporter
from .rays import DISTRIBUTIONS, generate
from .exporter import prometheus
from ._client import (DEFAULT_SOCKET, DEFAULT_TIMEOUT, MAX_TIMEOUT, Client,
                      RaytreeError, Tree)


def load_rays(path: str) -> Tuple[np.ndarray, np.ndarray]:
    """Rays from a .npy (n, 6) or .npz (origins, directions) file."""
    if path.endswith(".npz"):
        with np.load(path) as z:
            if "origins" not in z or "directions" not in z:
                raise ValueError(f"{path} must hold arrays 'origins' and "
                                 "'directions'")
            return z["origins"], z["directions"]
    a = np.load(path)
    if a.ndim != 2 or a.shape[1] != 6:
        raise ValueError(f"{path} holds shape {a.shape}; give (n, 6): "
                         "ox, oy, oz, dx, dy, dz per row")
    return a[:, :3], a[:, 3:]


def leaf_cones(t: Tree, directions: np.ndarray) -> Tuple[np.ndarray,
                                                        np.ndarray]:
    """Per leaf: its ray count, and the widest angle (degrees) between one
    of its rays and the leaf's mean direction (0 for a leaf of one ray)."""
    if t.leaves is None or t.first is None or len(t.leaves) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    d = np.asarray(directions, dtype=np.float64)[t.perm]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    starts = t.first[t.leaves].astype(np.int64)
    counts = t.count[t.leaves].astype(np.int64)
    mean = np.add.reduceat(d, starts, axis=0)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-300)
    leaf_of_ray = np.repeat(np.arange(len(starts)), counts)
    cos = np.clip(np.einsum("ij,ij->i", d, mean[leaf_of_ray]), -1, 1)
    widest = np.degrees(np.maximum.reduceat(np.arccos(cos), starts))
    return counts, np.where(counts >= 2, widest, 0.0)


def coherence(t: Tree, directions: np.ndarray) -> Dict[str, float]:
    """Per leaf with >= 2 rays: the widest angle between a ray and the
    leaf's mean direction (degrees); mean and max over leaves."""
    counts, widest = leaf_cones(t, directions)
    widest = widest[counts >= 2]
    if len(widest) == 0:
        return {}
    return {"cone_mean_deg": float(widest.mean()),
            "cone_max_deg": float(widest.max())}


def plot_leaves(t: Tree, origins: np.ndarray, directions: np.ndarray,
                path: str, n_leaves: int = 8) -> Dict[str, Any]:
    """How coherent the leaves are, at a glance. Top: like the paper's
    Figure 1, the largest leaves of the fullest root, each ray a short
    segment from its origin, one colour (and one legend entry) a leaf, and
    the same rays' (u, v) on the root's cube face. Bottom: over every leaf,
    histograms of the cone half-angle and of the leaf size. Returns what
    was drawn."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.collections import LineCollection
    except ImportError as e:
        raise RaytreeError("INVALID_ARGUMENT", "--plot needs matplotlib: "
                           "pip install matplotlib") from e
    if t.leaves is None or t.first is None or len(t.leaves) == 0:
        raise RaytreeError("INVALID_ARGUMENT", "--plot needs a tree with "
                           "leaves: give more than 0 valid rays")
    counts, widest = leaf_cones(t, directions)
    root = int(np.argmax(t.count[:6]))
    a, b, c = root // 2, (root // 2 + 1) % 3, (root // 2 + 2) % 3
    lo, hi = int(t.first[root]), int(t.first[root] + t.count[root])
    in_root = [k for k, x in enumerate(t.leaves) if lo <= t.first[x] < hi]
    in_root.sort(key=lambda k: -int(counts[k]))
    drawn = in_root[:n_leaves]
    fig, ax = plt.subplots(2, 2, figsize=(13, 11.5))
    o_all = np.asarray(origins, np.float64)
    d_all = np.asarray(directions, np.float64)
    scale = 0.08 * float(np.ptp(o_all[t.perm[lo:hi]][:, [b, c]]) or 1.0)
    for j, k in enumerate(drawn):
        leaf = int(t.leaves[k])
        rays = t.perm[t.first[leaf]:t.first[leaf] + t.count[leaf]]
        o, d = o_all[rays], d_all[rays]
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        colour = plt.cm.tab10(j % 10)
        label = f"leaf {k}: {int(counts[k])} rays, cone {widest[k]:.1f} deg"
        segs = np.stack([o[:, [b, c]], o[:, [b, c]] + scale * d[:, [b, c]]],
                        axis=1)
        ax[0, 0].add_collection(LineCollection(segs, colors=[colour],
                                               linewidths=0.6, label=label))
        ax[0, 1].scatter(d[:, b] / np.abs(d[:, a]), d[:, c] / np.abs(d[:, a]),
                         color=colour, s=4, label=label)
    ax[0, 0].autoscale()
    face = "-+"[root % 2] + "XYZ"[a]
    ax[0, 0].set(title=f"the {len(drawn)} largest leaves of root {face}: "
                       "ray origins and directions",
                 xlabel="xyz"[b], ylabel="xyz"[c], aspect="equal")
    ax[0, 0].legend(loc="upper left", bbox_to_anchor=(0, -0.12), ncol=2,
                    fontsize=7, frameon=False)
    ax[0, 1].set(title="their directions (u, v) on the cube face",
                 xlabel="u", ylabel="v", xlim=(-1, 1), ylim=(-1, 1),
                 aspect="equal")
    multi = counts >= 2
    cone_hist, edges = np.histogram(widest[multi], bins=40,
                                    range=(0, max(1.0, float(widest.max()))))
    ax[1, 0].bar(edges[:-1], cone_hist, width=np.diff(edges), align="edge",
                 color="tab:blue")
    if multi.any():
        med = float(np.median(widest[multi]))
        ax[1, 0].axvline(med, color="k", ls="--", lw=1,
                         label=f"median {med:.1f} deg")
        ax[1, 0].legend()
    ax[1, 0].set(title=f"cone half-angle of all {int(multi.sum())} leaves "
                       "with >= 2 rays",
                 xlabel="widest ray-to-mean angle in the leaf (deg)",
                 ylabel="leaves")
    size_edges = np.unique(np.geomspace(1, max(2, int(counts.max()) + 1),
                                        30).astype(int))
    size_hist, _ = np.histogram(counts, bins=size_edges)
    ax[1, 1].bar(size_edges[:-1], size_hist, width=np.diff(size_edges),
                 align="edge", color="tab:orange")
    ax[1, 1].set(title=f"size of all {len(counts)} leaves", xscale="log",
                 xlabel="rays in the leaf", ylabel="leaves")
    fig.suptitle(f"raytree: {len(t.perm)} rays in {len(t.leaves)} leaves; "
                 f"top: {len(drawn)} of them, one colour a leaf")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return {"leaves": int(len(counts)), "leaves_drawn": len(drawn),
            "cone_histogram_leaves": int(cone_hist.sum()),
            "size_histogram_leaves": int(size_hist.sum()),
            "legend_entries": len(ax[0, 0].get_legend().get_texts())}


class UsageError(Exception):
    """A bad value found after parsing (against the daemon's limits):
    reported like argparse's errors, exit status 2."""


def _client(args: argparse.Namespace,
            timeout: Optional[float] = None) -> Client:
    t = args.timeout if timeout is None else min(timeout, args.timeout)
    if args.tcp:
        host, port = args.tcp
        return Client(host=host, port=port, timeout=t)
    return Client(socket=args.socket, timeout=t)


def _seconds(text: str) -> float:
    """--timeout and --serve-timeout: seconds, finite, > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"takes seconds, got {text!r}") \
            from None
    if not 0 < v <= MAX_TIMEOUT:
        raise argparse.ArgumentTypeError(
            f"takes seconds > 0 and at most {MAX_TIMEOUT:.0f}, got {text}")
    return v


def _whole(lo: int, hi: int):
    """An argparse type: a whole number in lo .. hi."""
    def parse(text: str) -> int:
        try:
            v = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"takes a whole number, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(
                f"takes {lo} .. {hi}, got {text}")
        return v
    parse.__name__ = "number"
    return parse


def _host_port(lowest: int):
    """An argparse type: [HOST:]PORT as (host, port), HOST defaulting to
    127.0.0.1, PORT in lowest .. 65535."""
    def parse(text: str) -> Tuple[str, int]:
        host, _, port = text.rpartition(":")
        if host.startswith("[") and host.endswith("]"):  # [::1]:9100
            host = host[1:-1]
        if not port.isdigit() or not lowest <= int(port) <= 65535:
            raise argparse.ArgumentTypeError(
                f"takes [HOST:]PORT with PORT {lowest} .. 65535, got "
                f"{text!r}")
        return host or "127.0.0.1", int(port)
    parse.__name__ = "address"
    return parse


def _global_flags(p: argparse.ArgumentParser, defaults: bool) -> None:
    """The options every command takes. The commands' own copies have no
    defaults, so that a value given before the command is not reset by the
    command's parser."""
    env = os.environ.get("RAYTREE_SOCKET", DEFAULT_SOCKET)
    keep = {} if defaults else {"default": argparse.SUPPRESS}
    p.add_argument("--socket", metavar="PATH",
                   help=f"the daemon's Unix socket (default $RAYTREE_SOCKET "
                        f"or {DEFAULT_SOCKET}; now {env})",
                   **({"default": env} if defaults else keep))
    p.add_argument("--tcp", metavar="[HOST:]PORT", type=_host_port(1),
                   help="TCP instead of the Unix socket",
                   **({"default": None} if defaults else keep))
    p.add_argument("--timeout", metavar="SECONDS", type=_seconds,
                   help="give up on the daemon after this long (default "
                        f"{DEFAULT_TIMEOUT:g})",
                   **({"default": DEFAULT_TIMEOUT} if defaults else keep))


def _fits(c: Client, what: str, n: int) -> None:
    """n rays are no more than the daemon takes (its Info's max_rays):
    checked before they are made or sent."""
    limit = c.info()["limits"].get("max_rays")
    if limit is not None and n > limit:
        raise UsageError(f"{what}: {n} rays are more than this raytreed "
                         f"takes (max_rays {limit}); split the batch")


def cmd_classify(args: argparse.Namespace) -> int:
    want = ["nodes", "leaves"] + (["node_bounds"] if args.node_bounds else [])
    with _client(args) as c:
        if args.input:
            origins, directions = load_rays(args.input)
            source = args.input
            _fits(c, args.input, len(origins))
        else:
            _fits(c, "argument --rays", args.rays)
            origins, directions = generate(args.distribution, args.rays)
            source = f"{args.distribution} distribution"
        t = c.build(origins, directions, leaf_size=args.leaf_size,
                    max_depth=args.max_depth, uv_bounds=args.uv_bounds,
                    invalid=args.invalid, want=want,
                    leaf_order=args.leaf_order)
    summary = {"rays": int(t.n_rays), "valid": int(len(t.perm)),
               "invalid": int(len(t.invalid)), "nodes": int(t.n_nodes),
               "leaves": int(len(t.leaves)), "depth": int(t.depth),
               "rays_per_leaf": len(t.perm) / max(1, len(t.leaves)),
               "timings_ms": {k: v * 1e3 for k, v in t.timings.items()},
               **coherence(t, directions)}
    if args.plot:
        summary["plot"] = args.plot
        summary["plotted"] = plot_leaves(t, origins, directions, args.plot)
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"rays        {summary['rays']} from {source}, "
          f"{summary['valid']} valid, {summary['invalid']} invalid")
    print(f"tree        {summary['nodes']} nodes, {summary['leaves']} leaves, "
          f"depth {summary['depth']}, {summary['rays_per_leaf']:.1f} rays a "
          "leaf")
    print("timings ms  " + "  ".join(f"{k} {v:.2f}" for k, v in
                                     summary["timings_ms"].items()))
    if "cone_mean_deg" in summary:
        print(f"coherence   leaf cone half-angle: mean "
              f"{summary['cone_mean_deg']:.2f} deg, max "
              f"{summary['cone_max_deg']:.2f} deg")
    if args.plot:
        print(f"plot        {args.plot}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    with _client(args) as c:
        info = c.info()
    print(f"raytreed {info['version']} (protocol {info['protocol_version']})")
    print(f"device   {info['device_name']} ({info['device_type']})")
    for name, value in info["limits"].items():
        print(f"limit    {name} = {value}")
    print(f"options  {', '.join(info['options'])}")
    return 0


# The daemon's counters as Prometheus metrics: (metric, label or None,
# help). Counters of one kind become one metric with a label, so that
# summing a metric never counts anything twice.
def serve_metrics(args: argparse.Namespace) -> int:
    """`stats --serve`: /metrics over HTTP (exporter.serve_metrics)."""
    host, port = args.serve
    return exporter.serve_metrics(
        lambda timeout: _client(args, timeout=timeout), host, port,
        args.serve_connections, args.serve_timeout)


def cmd_stats(args: argparse.Namespace) -> int:
    if args.serve:
        return serve_metrics(args)
    with _client(args) as c:
        s = c.stats()
        if args.prometheus or args.openmetrics:
            sys.stdout.write(prometheus(s, c.info(), args.openmetrics))
            return 0
    print(f"uptime       {s['uptime_s']:.1f} s, {s['connections']} "
          f"connections, {s['queue_depth']} builds queued")
    for name, value in s["counters"].items():
        print(f"{name:22s} {value}")
    bounds = s["latency_bounds_ms"] + [float("inf")]
    for b, n in zip(bounds, s["latency_counts"]):
        if n:
            print(f"latency <= {b:g} ms: {n}")
    return 0


COMMANDS = ("classify", "info", "stats")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="raytree", description="Classify rays with raytreed, or ask it "
        "about itself. Without a command, classify.",
        epilog="Global options go before or after the command.")
    _global_flags(p, defaults=True)
    p.add_argument("--version", action="version",
                   version=f"raytree {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    c = sub.add_parser("classify", help="classify a batch of rays (the "
                       "default)", description="Classify a batch of rays: "
                       "from a file, or generated.")
    _global_flags(c, defaults=False)
    c.add_argument("input", nargs="?", help="rays in .npy (n, 6) or .npz")
    c.add_argument("--rays", type=_whole(0, 2**32 - 1), default=1 << 20,
                   help="rays to generate, at most the daemon's max_rays "
                   "(default %(default)s)")
    c.add_argument("--distribution", choices=DISTRIBUTIONS, default="uniform",
                   help="of the generated rays (default %(default)s)")
    c.add_argument("--leaf-size", type=_whole(1, 2**31), default=64,
                   help="split leaves with more rays (default %(default)s)")
    c.add_argument("--max-depth", type=_whole(0, 11), default=11,
                   help="0 .. 11 (default %(default)s)")
    c.add_argument("--uv-bounds", choices=("tight", "full"), default="tight",
                   help="(default %(default)s)")
    c.add_argument("--invalid", choices=("reject", "separate"),
                   default="reject", help="(default %(default)s)")
    c.add_argument("--leaf-order", choices=("key", "index"), default="key",
                   help="the order of the rays inside a leaf (default "
                   "%(default)s)")
    c.add_argument("--node-bounds", action="store_true",
                   help="ask for node bounds too")
    c.add_argument("--plot", metavar="OUT.png",
                   help="draw the leaves and their coherence")
    c.add_argument("--json", action="store_true", help="one JSON object")
    i = sub.add_parser("info", help="the daemon's version, device and limits")
    _global_flags(i, defaults=False)
    st = sub.add_parser("stats", help="the daemon's counters and latency")
    _global_flags(st, defaults=False)
    fmt = st.add_mutually_exclusive_group()
    fmt.add_argument("--prometheus", action="store_true",
                     help="the Prometheus text format")
    fmt.add_argument("--openmetrics", action="store_true",
                     help="the OpenMetrics text format")
    fmt.add_argument("--serve", metavar="[HOST:]PORT", type=_host_port(0),
                     help="serve the Prometheus format at /metrics over HTTP "
                          "(HOST defaults to 127.0.0.1)")
    st.add_argument("--serve-connections", metavar="N", type=_whole(1, 256),
                    default=8, help="with --serve: scrapes served at a time; "
                    "more wait for one to end (default %(default)s)")
    st.add_argument("--serve-timeout", metavar="SECONDS", type=_seconds,
                    default=10.0, help="with --serve: seconds a scrape may "
                    "take from connecting to its last byte (default "
                    "%(default)s)")
    return p


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = parser()
    # Without a command, classify. The global options (and their values)
    # and --help or --version alone leave the top level's help and version.
    if not any(w in COMMANDS for w in argv):
        takes_value = {"--socket", "--tcp", "--timeout"}
        rest, k = [], 0
        while k < len(argv):
            w = argv[k]
            if w in takes_value:
                k += 2
                continue
            if w.split("=", 1)[0] not in takes_value:
                rest.append(w)
            k += 1
        top = {"-h", "--help", "--version"}
        if any(w not in top for w in rest) or not any(w in top for w in rest):
            argv.insert(0, "classify")
    args = p.parse_args(argv)
    try:
        return {"classify": cmd_classify, "info": cmd_info,
                "stats": cmd_stats}[args.command](args)
    except UsageError as e:
        print(f"raytree: error: {e}", file=sys.stderr)
        return 2
    except RaytreeError as e:
        print(f"raytree: {e.code}: {e.message}", file=sys.stderr)
        return 1
    except MemoryError:
        print("raytree: out of memory: ask for fewer rays", file=sys.stderr)
        return 1
    except (OSError, ValueError) as e:
        print(f"raytree: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
