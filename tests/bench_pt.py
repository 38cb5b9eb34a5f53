#!/usr/bin/env python3
"""make bench-pt: the wavefront path tracer (build/raytree-pt) on the
terrain-and-boxes at 5K, 731K and 8M triangles and the bunny in a closed
room, and photons from the lights of the 731K terrain and the room
(--light), every bounce's batch traced in every order, against one
raytreed.

Writes docs/bench/pt.md (a summary per scene and bounce, then every
order), pt.json (the raw runs), pt.png (net speedup against bounce for each
scene) and the rendered images pt-terrain.png and pt-room.png.

Each measurement is repeated 7 times (5 on the 8M scene, whose run takes
minutes a repetition here, and for the photons); PT_REPS overrides that. PT_QUICK=1 shrinks
every scene and batch, to try the script out."""

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

BUILD = os.environ.get("RAYTREE_BUILD", "build")
OUT = sys.argv[1] if len(sys.argv) > 1 else "docs/bench"
REPS = os.environ.get("PT_REPS")
QUICK = os.environ.get("PT_QUICK") == "1"
# (label, scene arguments, width, height, spp, bounces, repetitions, tree
# orders, image file): the two big terrains get enough camera rays for 1M
# rays at bounce 2 (about 17 % and 10 % of camera rays survive to it). The
# biggest run last, without tree_origin (it never paid on the others), to
# keep it to minutes and under 5 GB.
SCENES = [
    ("5K terrain", ["--size", "50"], 1024, 768, 4, 3, 7, "key,index,origin",
     None),
    ("bunny room", ["--obj", "../shared/data/bunny.obj"], 640, 480, 8, 4, 7,
     "key,index,origin", "pt-room.png"),
    ("731K terrain", ["--size", "600"], 1280, 960, 5, 3, 7,
     "key,index,origin", "pt-terrain.png"),
    ("8M terrain", ["--size", "2000"], 1280, 960, 8, 3, 5, "key,index",
     None),
    # photons (--light) from the terrain's area light and the room's
    # ceiling light, in emission order: 1024 x 1024 of them
    ("731K terrain, photons", ["--size", "600", "--light"], 1024, 1024, 1, 3,
     5, "key,index", None),
    ("bunny room, photons", ["--obj", "../shared/data/bunny.obj", "--light"],
     1024, 1024, 1, 3, 5, "key,index", None),
]


def start_daemon(tmp):
    sock = os.path.join(tmp, "rt.sock")
    log = open(os.path.join(tmp, "log"), "w+")
    d = subprocess.Popen([os.path.join(BUILD, "raytreed"), "--socket", sock,
                          "--log-level", "warn"], stderr=log)
    while "raytreed: ready" not in open(log.name).read():
        if d.poll() is not None:
            sys.exit("bench_pt: raytreed did not start")
        time.sleep(0.05)
    device = open(log.name).read().split('device="')[1].split('"')[0]
    return d, sock, device


def run_scene(sock, label, args, w, h, spp, bounces, reps, leaf_orders,
              image):
    if QUICK:
        light = ["--light"] if "--light" in args else []
        args = ["--size", "30", *light] if args[0] == "--size" else args
        w, h, spp = 96, 64, 2
    cmd = [os.path.join(BUILD, "raytree-pt"), "--socket", sock, *args,
           "--width", str(w), "--height", str(h), "--spp", str(spp),
           "--bounces", str(bounces), "--reps", REPS or str(reps),
           "--leaf-orders", leaf_orders, "--json"]
    if image:
        cmd += ["--png", os.path.join(OUT, image)]
    t0 = time.time()
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"bench_pt: {label}: raytree-pt exited {p.returncode}\n"
                 f"{p.stderr}{p.stdout[:2000]}")
    r = json.loads(p.stdout)
    r.update(label=label, command=" ".join(cmd[0:1] + cmd[3:]),
             seconds=round(time.time() - t0, 1))
    assert r["identical"], f"{label}: the orders disagree"
    assert r["agreement"]["unexplained"] == 0, f"{label}: {r['agreement']}"
    if image:
        shrink(os.path.join(OUT, image))
    print(f"bench_pt: {label}: {r['triangles']} triangles, rays a bounce "
          f"{r['rays_per_bounce']}, {r['seconds']} s; net speedup "
          + ", ".join(f"b{b['bounce']} {b['net_speedup']:.2f}x "
                      f"({b['best_order']}; tree {b['tree_net_speedup']:.2f}x)"
                      for b in r["bounces"]), file=sys.stderr)
    return r


def shrink(path, width=640):
    """Halves an image until it is at most width wide (box filter), so a
    noisy frame stays a few hundred KB in docs/. Needs Pillow, which
    matplotlib brings."""
    try:
        from PIL import Image
    except ImportError:
        return
    im = Image.open(path)
    while im.width > width:
        im = im.resize((im.width // 2, im.height // 2), Image.BOX)
    im.save(path, optimize=True)


def fmt_x(v):
    return f"{v:.2f}x"


def summary_table(rows):
    lines = [
        "| scene | triangles | bounce | rays | natural ms | best order | "
        "net speedup | best tree order | tree trace alone | tree net serial "
        "| tree net overlapped | classification hidden | Morton trace alone "
        "| Morton net overlapped | stream_natural trace | stream_tree trace "
        "| stream_tree net | tree's share |",
        "| --- | ---: | ---: | ---: | ---: | --- | ---: | --- | ---: | ---: | "
        "---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        for b in r["bounces"]:
            m = b["orders"]["morton"]
            t = b["orders"][b["best_tree_order"]]
            lines.append(
                f"| {r['label']} | {r['triangles']} | {b['bounce']} | "
                f"{b['rays']} | {b['natural_ms']:.1f} | {b['best_order']} | "
                f"{fmt_x(b['net_speedup'])} | {b['best_tree_order']} | "
                f"{fmt_x(t['trace_ratio_median'])} | "
                f"{fmt_x(b['tree_net_speedup_serial'])} | "
                f"{fmt_x(t['net_ratio_median'])} | "
                f"{100 * b['tree_hidden_fraction']:.0f} % | "
                f"{fmt_x(m['trace_ratio_median'])} | "
                f"{fmt_x(m['net_ratio_median'])} | "
                + stream_cells(b) + " |")
    return lines


def stream_cells(b):
    """libraytree_trace against Embree natural: medians of per-run ratios;
    the tree's share = stream_tree's trace ratio / stream_natural's."""
    sn, st = b["orders"].get("stream_natural"), b["orders"].get("stream_tree")
    if not sn or not st:
        return "- | - | - | -"
    return (f"{fmt_x(sn['trace_ratio_median'])} | "
            f"{fmt_x(st['trace_ratio_median'])} | "
            f"{fmt_x(st['net_ratio_median'])} | "
            f"{fmt_x(st['trace_ratio_median'] / sn['trace_ratio_median'])}")


def order_table(r):
    lines = [
        f"### {r['label']}: {r['triangles']} triangles, {r['width']} x "
        f"{r['height']} x {r['spp']} spp",
        "",
        f"`{r['command']}` ({r['seconds']} s)",
        "",
        "| bounce | rays | order | trace ms | classify ms (round trip + "
        "leaves) | net serial ms | net overlapped ms | trace alone | net "
        "overlapped | origin step | direction step |",
        "| ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
        "| ---: |",
    ]
    for b in r["bounces"]:
        nat = b["natural_ms"]
        for name, o in b["orders"].items():
            cls = f"{o['classify_ms']:.1f}"
            if name.startswith("tree"):
                cls += f" ({o['roundtrip_ms']:.1f} + {o['leaf_ms']:.1f})"
            lines.append(
                f"| {b['bounce']} | {b['rays']} | {name} | "
                f"{o['trace_ms']:.1f} | {cls} | {o['net_ms_serial']:.1f} | "
                f"{o['net_ms_overlapped']:.1f} | "
                f"{fmt_x(nat / o['trace_ms'])} | "
                f"{fmt_x(nat / o['net_ms_overlapped'])} | "
                f"{o['origin_step']:.4f} | {o['direction_step_deg']:.1f}° |")
    return lines


def plot(rows, path):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("bench_pt: pip install matplotlib for pt.png", file=sys.stderr)
        return
    fig, axes = plt.subplots(1, len(rows), figsize=(4.2 * len(rows), 4),
                             sharey=True)
    for ax, r in zip(axes, rows):
        bs = [b["bounce"] for b in r["bounces"]]
        nat = [b["natural_ms"] for b in r["bounces"]]
        for name, style in (("tree_key", "o-"), ("tree_index", "s-"),
                            ("tree_origin", "^-"), ("morton", "D--"),
                            ("natural_packets", "x:"),
                            ("stream_natural", "v-"), ("stream_tree", "P-")):
            if name in r["bounces"][0]["orders"]:
                ax.plot(bs, [n / b["orders"][name]["net_ms_overlapped"]
                             for n, b in zip(nat, r["bounces"])], style,
                        label=f"{name}, net overlapped")
        ax.plot(bs, [b["tree_trace_speedup"] for b in r["bounces"]], "k:",
                lw=1, label="best tree order, trace alone")
        ax.plot(bs, [b["net_speedup"] for b in r["bounces"]], "g-", lw=2.5,
                alpha=0.4, label="policy (best order)")
        ax.axhline(1.0, color="grey", lw=0.8)
        ax.axhline(1.3, color="green", lw=0.8, ls="--")
        ax.set(title=f"{r['label']} ({r['triangles'] // 1000}K tris)",
               xlabel="bounce", xticks=bs)
    axes[0].set_ylabel("speedup over natural order")
    axes[0].legend(fontsize=7)  # the first scene has every order
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    os.makedirs(OUT, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="raytree-pt-")
    d, sock, device = start_daemon(tmp)
    rows = []
    try:
        for scene in SCENES:
            rows.append(run_scene(sock, *scene))
    finally:
        d.send_signal(signal.SIGTERM)
        d.wait()
        shutil.rmtree(tmp, ignore_errors=True)
    with open(os.path.join(OUT, "pt.json"), "w") as f:
        json.dump({"device": device, "rows": rows}, f, indent=1)
    r0 = rows[0]
    lines = [
        "# A wavefront path tracer through Embree, bounce by bounce",
        "",
        f"Daemon device: {device}. Embree 3 on {r0['threads']} thread(s); "
        f"the daemon classifies chunks of {r0['chunk_rays']} rays "
        f"(leaf_size {r0['leaf_size']}); medians of "
        f"{' / '.join(str(r['reps']) for r in rows)} runs of each "
        "measurement (scene by scene), orders interleaved, in one run of `make "
        "bench-pt` (`tests/bench_pt.py`) on the shared 2-core development "
        "machine, so single figures carry about ±20 % noise. "
        f"leaf_order index made on the {r0['leaf_order_source']} "
        "(client/examples/pt/README.md). Every Embree order gave the same hit "
        "for every ray of every bounce and the same radiance for every path in "
        "every scene; the stream orders (libraytree_trace, docs/TRACE.md) "
        "against Embree's natural hits: "
        + "; ".join(f"{r['label']} {r['agreement']['same_primitive']} of "
                    f"{r['agreement']['rays']} the same triangle, "
                    f"{r['agreement']['near_ties']} near ties, "
                    f"{r['agreement']['shared_edges']} shared edges, "
                    f"{r['agreement']['unexplained']} unexplained"
                    for r in rows) + ".",
        "",
        "net speedup = median natural trace time / the best order's median "
        "overlapped net time (natural itself among the candidates: the "
        "policy keeps it when no classification pays). Tree figures are for "
        "the best tree order (least overlapped net time): trace alone = the "
        "median over runs of natural's trace time / its trace time in the "
        "same run; net serial = natural / (trace + classification), medians; "
        "net overlapped = the median over runs of natural / the wall time of "
        "the pipeline that sends chunk k + 1 before tracing chunk k. "
        "Classification hidden = the part of the classification time the "
        "pipeline saved. The Morton columns are medians of ratios too.",
        "",
        *summary_table(rows),
        "",
        "![net speedup against bounce](pt.png)",
        "",
        "Rendered by the same runs: ![terrain, 731K](pt-terrain.png) "
        "![bunny room](pt-room.png)",
        "",
        "## Every order",
        "",
        "Origin step: the mean distance between the origins of rays traced "
        "one after the other, in scene extents; direction step: the mean "
        "angle between their directions. They show what each order trades.",
        "",
    ]
    for r in rows:
        lines += order_table(r) + [""]
    with open(os.path.join(OUT, "pt.md"), "w") as f:
        f.write("\n".join(lines))
    plot(rows, os.path.join(OUT, "pt.png"))
    print(f"bench_pt: wrote {OUT}/pt.md, pt.json, pt.png and the images",
          file=sys.stderr)


if __name__ == "__main__":
    main()
