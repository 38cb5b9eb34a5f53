"""The `raytree` console script.

    raytree [--socket PATH | --tcp HOST:PORT] [RAYS.npy|RAYS.npz]
            [--rays N] [--distribution NAME] [--leaf-size N] [--max-depth D]
            [--uv-bounds tight|full] [--invalid reject|separate]
            [--node-bounds] [--plot OUT.png] [--json]
    raytree info  [--socket PATH | --tcp HOST:PORT]
    raytree stats [--socket PATH | --tcp HOST:PORT]

A .npy file holds an (n, 6) array (origins, then directions, per row); a
.npz file holds `origins` and `directions`, each (n, 3). Without a file the
rays come from a generated distribution.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, List, Optional, Tuple

import numpy as np

from ._client import Client, RaytreeError, Tree

DISTRIBUTIONS = ("uniform", "camera", "hemisphere", "directional", "clustered")


def generate(name: str, n: int, seed: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """n rays of a named distribution, like the C tests' generators."""
    rng = np.random.default_rng(seed)

    def sphere(k: int) -> np.ndarray:
        z = rng.uniform(-1, 1, k)
        phi = rng.uniform(0, 2 * np.pi, k)
        r = np.sqrt(np.maximum(0, 1 - z * z))
        return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)

    if name == "uniform":
        o, d = rng.uniform(-1, 1, (n, 3)), sphere(n)
    elif name == "camera":
        o = np.tile([0.5, 1.5, -4.0], (n, 1))
        d = np.stack([0.6 * rng.uniform(-1, 1, n), 0.45 * rng.uniform(-1, 1, n),
                      np.ones(n)], axis=1)
    elif name == "hemisphere":
        face = rng.integers(0, 6, n)
        axis, sign = face // 2, np.where(face % 2 == 1, 1.0, -1.0)
        o = rng.uniform(-1, 1, (n, 3))
        o[np.arange(n), axis] = sign
        u1, u2 = rng.uniform(0, 1, n), rng.uniform(0, 2 * np.pi, n)
        d = np.empty((n, 3))
        d[np.arange(n), axis] = sign * np.sqrt(1 - u1)
        d[np.arange(n), (axis + 1) % 3] = np.sqrt(u1) * np.cos(u2)
        d[np.arange(n), (axis + 2) % 3] = np.sqrt(u1) * np.sin(u2)
    elif name == "directional":
        o = rng.uniform(-5, 5, (n, 3))
        d = np.tile(sphere(1)[0], (n, 1))
    elif name == "clustered":
        centers_o, centers_d = rng.uniform(-10, 10, (8, 3)), sphere(8)
        c = rng.integers(0, 8, n)
        o = centers_o[c] + rng.uniform(-0.005, 0.005, (n, 3))
        d = centers_d[c] + rng.uniform(-0.01, 0.01, (n, 3))
    else:
        raise ValueError(f"unknown distribution {name!r}: choose one of "
                         f"{', '.join(DISTRIBUTIONS)}")
    return o.astype(np.float32), d.astype(np.float32)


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


def coherence(t: Tree, directions: np.ndarray) -> Dict[str, float]:
    """Per leaf with >= 2 rays: the widest angle between a ray and the
    leaf's mean direction (degrees); mean and max over leaves."""
    if t.leaves is None or t.first is None or len(t.leaves) == 0:
        return {}
    d = np.asarray(directions, dtype=np.float64)[t.perm]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    starts = t.first[t.leaves].astype(np.int64)
    counts = t.count[t.leaves].astype(np.int64)
    mean = np.add.reduceat(d, starts, axis=0)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-300)
    leaf_of_ray = np.repeat(np.arange(len(starts)), counts)
    cos = np.clip(np.einsum("ij,ij->i", d, mean[leaf_of_ray]), -1, 1)
    widest = np.degrees(np.maximum.reduceat(np.arccos(cos), starts))
    widest = widest[counts >= 2]
    if len(widest) == 0:
        return {}
    return {"cone_mean_deg": float(widest.mean()),
            "cone_max_deg": float(widest.max())}


def plot_leaves(t: Tree, origins: np.ndarray, directions: np.ndarray,
                path: str, n_leaves: int = 12) -> None:
    """Like the paper's Figure 1: the largest leaves of the fullest root,
    each ray a short segment from its origin, one colour a leaf; and the
    same rays' (u, v) on the root's cube face."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise RaytreeError("INVALID_ARGUMENT", "--plot needs matplotlib: "
                           "pip install matplotlib") from e
    root = int(np.argmax(t.count[:6]))
    a, b, c = root // 2, (root // 2 + 1) % 3, (root // 2 + 2) % 3
    lo, hi = int(t.first[root]), int(t.first[root] + t.count[root])
    leaves = [int(x) for x in t.leaves if lo <= t.first[x] < hi]
    leaves.sort(key=lambda x: -int(t.count[x]))
    fig, ax = plt.subplots(1, 2, figsize=(12, 5.5))
    o_all = np.asarray(origins, np.float64)
    d_all = np.asarray(directions, np.float64)
    scale = 0.08 * float(np.ptp(o_all[t.perm[lo:hi]][:, [b, c]]) or 1.0)
    for k, leaf in enumerate(leaves[:n_leaves]):
        rays = t.perm[t.first[leaf]:t.first[leaf] + t.count[leaf]]
        o, d = o_all[rays], d_all[rays]
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        colour = plt.cm.tab20(k % 20)
        for oi, di in zip(o, d):
            ax[0].plot([oi[b], oi[b] + scale * di[b]],
                       [oi[c], oi[c] + scale * di[c]], color=colour, lw=0.6)
        ax[1].scatter(d[:, b] / np.abs(d[:, a]), d[:, c] / np.abs(d[:, a]),
                      color=colour, s=4)
    face = "-+"[root % 2] + "XYZ"[a]
    ax[0].set(title=f"rays of the {min(n_leaves, len(leaves))} largest "
                    f"leaves of root {face}: origin, direction",
              xlabel="xyz"[b], ylabel="xyz"[c], aspect="equal")
    ax[1].set(title="their directions (u, v) on the cube face",
              xlabel="u", ylabel="v", xlim=(-1, 1), ylim=(-1, 1),
              aspect="equal")
    fig.suptitle(f"raytree: {len(t.perm)} rays in {len(t.leaves)} leaves, "
                 "one colour a leaf")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _client(args: argparse.Namespace) -> Client:
    if args.tcp:
        host, _, port = args.tcp.rpartition(":")
        return Client(host=host or "127.0.0.1", port=int(port))
    return Client(socket=args.socket)


def _connection_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--socket", default=os.environ.get("RAYTREE_SOCKET",
                                                      "/run/raytree.sock"),
                   help="the daemon's Unix socket (default $RAYTREE_SOCKET "
                        "or /run/raytree.sock)")
    p.add_argument("--tcp", help="HOST:PORT instead of the Unix socket")


def cmd_classify(args: argparse.Namespace) -> int:
    if args.input:
        origins, directions = load_rays(args.input)
        source = args.input
    else:
        origins, directions = generate(args.distribution, args.rays)
        source = f"{args.distribution} distribution"
    want = ["nodes", "leaves"] + (["node_bounds"] if args.node_bounds else [])
    with _client(args) as c:
        t = c.build(origins, directions, leaf_size=args.leaf_size,
                    max_depth=args.max_depth, uv_bounds=args.uv_bounds,
                    invalid=args.invalid, want=want)
    summary = {"rays": int(t.n_rays), "valid": int(len(t.perm)),
               "invalid": int(len(t.invalid)), "nodes": int(t.n_nodes),
               "leaves": int(len(t.leaves)), "depth": int(t.depth),
               "rays_per_leaf": len(t.perm) / max(1, len(t.leaves)),
               "timings_ms": {k: v * 1e3 for k, v in t.timings.items()},
               **coherence(t, directions)}
    if args.plot:
        plot_leaves(t, origins, directions, args.plot)
        summary["plot"] = args.plot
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


def prometheus(s: Dict, info: Dict) -> str:
    """The stats in the Prometheus text format (node exporter's textfile
    collector reads it): counters, gauges and the latency histogram."""
    lines = []
    for name, value in s["counters"].items():
        metric = f"raytree_{name}_total"
        lines += [f"# TYPE {metric} counter", f"{metric} {value}"]
    for name, value in (("queue_depth", s["queue_depth"]),
                        ("connections", s["connections"]),
                        ("uptime_seconds", s["uptime_s"])):
        lines += [f"# TYPE raytree_{name} gauge", f"raytree_{name} {value}"]
    lines.append("# TYPE raytree_latency_seconds histogram")
    total = 0
    for bound, n in zip(s["latency_bounds_ms"] + [float("inf")],
                        s["latency_counts"]):
        total += n
        le = "+Inf" if bound == float("inf") else repr(bound / 1e3)
        lines.append(f'raytree_latency_seconds_bucket{{le="{le}"}} {total}')
    lines.append(f"raytree_latency_seconds_count {total}")
    device = info["device_name"].replace("\\", "\\\\").replace('"', '\\"')
    lines += ["# TYPE raytree_info gauge",
              f'raytree_info{{version="{info["version"]}",device="{device}",'
              f'device_type="{info["device_type"]}"}} 1']
    return "\n".join(lines) + "\n"


def cmd_stats(args: argparse.Namespace) -> int:
    with _client(args) as c:
        s = c.stats()
        if args.prometheus:
            sys.stdout.write(prometheus(s, c.info()))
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


def main(argv: Optional[List[str]] = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = "classify"
    if argv and argv[0] in ("info", "stats", "classify"):
        command, argv = argv[0], argv[1:]
    p = argparse.ArgumentParser(prog=f"raytree {command}".strip())
    _connection_flags(p)
    if command == "stats":
        p.add_argument("--prometheus", action="store_true",
                       help="the Prometheus text format")
    if command == "classify":
        p.add_argument("input", nargs="?", help="rays in .npy (n, 6) or .npz")
        p.add_argument("--rays", type=int, default=1 << 20)
        p.add_argument("--distribution", choices=DISTRIBUTIONS,
                       default="uniform")
        p.add_argument("--leaf-size", type=int, default=64)
        p.add_argument("--max-depth", type=int, default=11)
        p.add_argument("--uv-bounds", choices=("tight", "full"),
                       default="tight")
        p.add_argument("--invalid", choices=("reject", "separate"),
                       default="reject")
        p.add_argument("--node-bounds", action="store_true")
        p.add_argument("--plot", metavar="OUT.png")
        p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    try:
        return {"classify": cmd_classify, "info": cmd_info,
                "stats": cmd_stats}[command](args)
    except RaytreeError as e:
        print(f"raytree: {e.code}: {e.message}", file=sys.stderr)
        return 1
    except (OSError, ValueError) as e:
        print(f"raytree: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
