#!/usr/bin/env python3
"""Plots the speed-against-coherence-error table of build/bench_engine.

usage: bench_plot.py ERROR_JSON OUT_PNG

ERROR_JSON is the error.json that bench_engine writes: an array of rows with
dist, device, n, max_depth, leaf_size, uv_bounds, ms (median build time) and
cone_mean_deg (mean over leaves of the cone half-angle about the mean
direction). One panel per distribution: build time (ms) on x, mean leaf cone
angle (degrees) on y; one colour and marker per leaf_size, filled markers for
uv_bounds tight and hollow for full, and a line through the points of each
(leaf_size, uv_bounds) in depth order. Points are labelled with their
max_depth where a label fits: labels are placed greedily, each at the first
of a few offsets where it overlaps no other label and no marker, and left
out where none is free (the line's order still tells the depth).
"""
import json
import sys

DPI = 110


def place_labels(fig, ax, labels):
    """Annotates each point with its text at the first offset where the
    label's box (as the renderer measures it) overlaps no placed label and
    no marker; skips it where none is free."""
    renderer = fig.canvas.get_renderer()
    to_px = ax.transData.transform
    half = 4.5 * fig.dpi / 72.0  # half a marker's width, in pixels
    taken = [(x - half, y - half, x + half, y + half)
             for x, y in (to_px((lx, ly)) for lx, ly, _, _ in labels)]
    offsets = [(6, 5), (6, -12), (-6, 5), (-6, -12), (9, -4), (-9, -4)]
    for lx, ly, text, colour in labels:
        for dx, dy in offsets:
            t = ax.annotate(text, (lx, ly), textcoords="offset points",
                            xytext=(dx, dy), fontsize=7, color=colour,
                            ha="left" if dx > 0 else "right")
            e = t.get_window_extent(renderer)
            box = (e.x0 - 1, e.y0 - 1, e.x1 + 1, e.y1 + 1)
            if all(box[2] <= o[0] or box[0] >= o[2] or box[3] <= o[1] or
                   box[1] >= o[3] for o in taken):
                taken.append(box)
                break
            t.remove()


def main(argv):
    if len(argv) != 3:
        print("usage: bench_plot.py ERROR_JSON OUT_PNG", file=sys.stderr)
        return 2
    try:
        import matplotlib
    except ImportError:
        print("bench_plot.py: matplotlib is missing; run `pip install "
              "matplotlib`", file=sys.stderr)
        return 1
    matplotlib.use("Agg")
    with open(argv[1]) as f:
        rows = json.load(f)
    if not isinstance(rows, list) or not rows:
        print("bench_plot.py: %s holds no error rows" % argv[1],
              file=sys.stderr)
        return 1
    fig = plot(rows)
    fig.savefig(argv[2], dpi=DPI)
    print("bench_plot.py: wrote %s" % argv[2])
    return 0


def plot(rows):
    """The figure of error.json's rows (a list of dicts)."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    dists = []
    for r in rows:
        if r["dist"] not in dists:
            dists.append(r["dist"])
    leaf_sizes = sorted({r["leaf_size"] for r in rows})
    uvs = [u for u in ("tight", "full") if any(r["uv_bounds"] == u
                                               for r in rows)]
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:red",
               "tab:purple", "tab:brown"]
    markers = ["o", "s", "^", "D", "v", "P"]
    style = {ls: (colours[i % len(colours)], markers[i % len(markers)])
             for i, ls in enumerate(leaf_sizes)}

    cols = 2 if len(dists) > 1 else 1
    nrows = (len(dists) + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(7.5 * cols, 5.8 * nrows),
                             squeeze=False, dpi=DPI)
    for ax in axes.flat[len(dists):]:
        ax.set_visible(False)
    to_label = []
    for ax, dist in zip(axes.flat, dists):
        labels = []  # (x, y, text, colour) to place once the axes are set
        sub = [r for r in rows if r["dist"] == dist]
        for ls in leaf_sizes:
            colour, marker = style[ls]
            for uv in uvs:
                pts = sorted((r for r in sub if r["leaf_size"] == ls
                              and r["uv_bounds"] == uv),
                             key=lambda r: r["max_depth"])
                pts = [r for r in pts if r["ms"] is not None
                       and r["cone_mean_deg"] is not None]
                if not pts:
                    continue
                xs = [r["ms"] for r in pts]
                ys = [r["cone_mean_deg"] for r in pts]
                ax.plot(xs, ys, color=colour, linewidth=0.8, alpha=0.5,
                        linestyle="-" if uv == "tight" else "--")
                ax.scatter(xs, ys, marker=marker, s=46, edgecolors=colour,
                           facecolors=colour if uv == "tight" else "none",
                           linewidths=1.4, zorder=3)
                labels += [(r["ms"], r["cone_mean_deg"],
                            "d%d" % r["max_depth"], colour) for r in pts]
        n = sub[0].get("n")
        ax.set_title("%s rays%s" % (dist, " (n = %d)" % n if n else ""))
        ax.set_xlabel("median build time (ms)")
        ax.set_ylabel("mean leaf cone half-angle (degrees)")
        ax.grid(True, alpha=0.3)
        to_label.append((ax, labels))

    handles = [Line2D([], [], color=style[ls][0], marker=style[ls][1],
                      linestyle="", markersize=7, label="leaf_size %d" % ls)
               for ls in leaf_sizes]
    for uv in uvs:
        handles.append(Line2D([], [], color="grey", marker="o",
                              markerfacecolor="grey" if uv == "tight"
                              else "none",
                              linestyle="-" if uv == "tight" else "--",
                              markersize=7, label="uv_bounds %s" % uv))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles),
               fontsize=9, frameon=False)
    device = rows[0].get("device", "unknown device")
    fig.suptitle("raytree build time against coherence error "
                 "(labels: max_depth)\n%s" % device, fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    for ax, labels in to_label:  # where the layout has put each panel
        place_labels(fig, ax, labels)
    return fig


if __name__ == "__main__":
    sys.exit(main(sys.argv))
