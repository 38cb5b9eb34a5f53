#!/usr/bin/env python3
"""make bench-ao: ambient occlusion through Embree in four orders (and
shuffled), for several scene sizes and ray counts, against one raytreed.

Writes docs/bench/ao.md (the table), ao.json, ao.png (trace time per order;
net speedup against scene size) and ao-image.png (one rendered frame)."""

import json
import os
import signal
import subprocess
import sys
import tempfile
import time

BUILD = os.environ.get("RAYTREE_BUILD", "build")
OUT = sys.argv[1] if len(sys.argv) > 1 else "docs/bench"
# (terrain size G: 2 G^2 triangles plus boxes, image side, AO rays a hit)
SCENES = [50, 200, 600]
RAYS = [("1M", 640, 4), ("4M", 1280, 4)]
# How the rays reach the daemon: inline with the default leaf order, and
# through a shared-memory region under leaf_order = index, the cheapest
# round trip a renderer can have.
TRANSPORTS = [("inline, key", []),
              ("shm, index", ["--shm", "--leaf-order", "index"])]


def main():
    os.makedirs(OUT, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="raytree-ao-")
    sock = os.path.join(tmp, "rt.sock")
    log = open(os.path.join(tmp, "log"), "w+")
    d = subprocess.Popen([os.path.join(BUILD, "raytreed"), "--socket", sock,
                          "--log-level", "warn"], stderr=log)
    while "raytreed: ready" not in open(log.name).read():
        if d.poll() is not None:
            sys.exit("raytreed did not start")
        time.sleep(0.05)
    rows = []
    try:
        for g in SCENES:
            for label, side, spp in RAYS:
                for transport, extra in TRANSPORTS:
                    args = [os.path.join(BUILD, "raytree-ao"), "--socket",
                            sock, "--size", str(g), "--width", str(side),
                            "--height", str(side), "--spp", str(spp),
                            "--reps", "3", "--json"] + extra
                    if g == SCENES[-1] and label == "1M" and not extra:
                        args += ["--png", os.path.join(OUT, "ao-image.png")]
                    r = json.loads(subprocess.run(
                        args, capture_output=True, text=True,
                        check=True).stdout)
                    r.update(size=g, label=label, transport=transport)
                    rows.append(r)
                    print(f"bench_ao: {r['triangles']} triangles, "
                          f"{r['rays']} rays, {transport}: net (c') "
                          f"{r['net_speedup']['leaf_packets_spatial']:.2f}x "
                          "over pixel order, "
                          f"{r['net_speedup_vs_shuffled']['leaf_packets_spatial']:.2f}x "
                          "over shuffled", file=sys.stderr)
    finally:
        d.send_signal(signal.SIGTERM)
        d.wait()
    device = open(log.name).read().split('device="')[1].split('"')[0]
    with open(os.path.join(OUT, "ao.json"), "w") as f:
        json.dump({"device": device, "rows": rows}, f, indent=1)
    ms = lambda s: f"{1e3 * s:.1f}"
    lines = [
        "# Ambient occlusion through Embree, with and without the ray tree",
        "",
        f"Daemon device: {device}. Embree 3 on one CPU thread "
        "(`rtcNewDevice(\"threads=1\")`), the same rays traced in every order; "
        "medians of 3 runs of `build/raytree-ao` measured in one run of "
        "`make bench-ao` (`tests/bench_ao.py`). Orders: (a) pixel order, as "
        "generated; (b) raytreed's perm, one ray at a time; (c) leaf by leaf, "
        "`rtcOccluded16` packets; (c') the same, with the leaves ordered by a "
        "Morton code of their first ray's origin; (d) a 64-bit Morton "
        "origin-direction key, radix sorted; (s) shuffled. Net speedup = "
        "trace time of the base order / (trace time + classification: the "
        "daemon round trip for (b), (c), plus the leaf sort for (c'), the "
        "sort for (d)). Every order gave the same occlusion for every ray in "
        "every row. Each batch goes to the daemon twice: inline (the rays and "
        "the answer's arrays on the socket) with `leaf_order = key`, and "
        "through a shared-memory region (`--shm`: the rays written into it "
        "once, before the timing, as a renderer would make them there) with "
        "`leaf_order = index`.",
        "",
        "| triangles | rays | transport | classify ms | Morton sort ms | "
        "(a) ms | (b) ms | (c) ms | (c') ms | (d) ms | (s) ms | "
        "net (c) / (c') / (d) vs (a) | net (b) / (c) / (c') / (d) vs (s) |",
        "| ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
        "| ---: | --- | --- |",
    ]
    for r in rows:
        t, n, ns = r["trace_s"], r["net_speedup"], r["net_speedup_vs_shuffled"]
        lines.append(
            f"| {r['triangles']} | {r['rays']} | {r['transport']} | "
            f"{ms(r['classify_s'])} | "
            f"{ms(r['morton_sort_s'])} | {ms(t['original'])} | {ms(t['perm'])} | "
            f"{ms(t['leaf_packets'])} | {ms(t['leaf_packets_spatial'])} | "
            f"{ms(t['morton'])} | {ms(t['shuffled'])} | "
            f"{n['leaf_packets']:.2f}x / {n['leaf_packets_spatial']:.2f}x / "
            f"{n['morton']:.2f}x | {ns['perm']:.2f}x / "
            f"{ns['leaf_packets']:.2f}x / {ns['leaf_packets_spatial']:.2f}x / "
            f"{ns['morton']:.2f}x |")
        assert r["differ"] == 0
    with open(os.path.join(OUT, "ao.md"), "w") as f:
        f.write("\n".join(lines) + "\n\n![AO frame](ao-image.png)\n\n"
                "![trace time per order](ao.png)\n")
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("bench_ao: pip install matplotlib for ao.png", file=sys.stderr)
        return
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    names = [("original", "(a) pixel order"), ("perm", "(b) perm"),
             ("leaf_packets", "(c) leaf packets"),
             ("leaf_packets_spatial", "(c') leaves by origin"),
             ("morton", "(d) Morton"), ("shuffled", "(s) shuffled")]
    # The inline rows' trace times (the shared-memory rows differ in (b),
    # (c) and (c') by their leaf order, not by the transport).
    traced = [r for r in rows if r["transport"] == TRANSPORTS[0][0]]
    labels = [f"{r['triangles'] // 1000}K tris\n{r['rays'] / 1e6:.1f}M rays"
              for r in traced]
    width = 0.14
    for k, (key, name) in enumerate(names):
        ax[0].bar([i + k * width for i in range(len(traced))],
                  [1e3 * r["trace_s"][key] for r in traced], width, label=name)
    ax[0].set_xticks([i + 2 * width for i in range(len(traced))], labels,
                     fontsize=7)
    ax[0].set(ylabel="trace time (ms)", title="trace time per order")
    ax[0].legend(fontsize=7)
    for label, _, _ in RAYS:
        for transport, _ in TRANSPORTS:
            sub = [r for r in rows
                   if r["label"] == label and r["transport"] == transport]
            tris = [r["triangles"] for r in sub]
            ax[1].plot(tris, [r["net_speedup_vs_shuffled"]["leaf_packets_spatial"]
                              for r in sub], "D-" if sub[0]["shm"] else "o-",
                       label=f"(c') vs shuffled, {label} rays, {transport}")
            ax[1].plot(tris, [r["net_speedup"]["leaf_packets_spatial"]
                              for r in sub], "^:" if sub[0]["shm"] else "v:",
                       label=f"(c') vs pixel order, {label} rays, {transport}")
        sub = [r for r in traced if r["label"] == label]
        ax[1].plot([r["triangles"] for r in sub],
                   [r["net_speedup_vs_shuffled"]["morton"] for r in sub], "s--",
                   label=f"(d) vs shuffled, {label} rays")
    ax[1].axhline(1.0, color="grey", lw=0.8)
    ax[1].axhline(1.3, color="green", lw=0.8, ls="--")
    ax[1].set(xscale="log", xlabel="triangles", ylabel="net speedup",
              title="net speedup, classification counted")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, "ao.png"), dpi=110)
    print(f"bench_ao: wrote {OUT}/ao.md, ao.json, ao.png, ao-image.png")


if __name__ == "__main__":
    main()
