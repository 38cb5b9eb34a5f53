"""Plots bench_ratio's JSON: the engine's ns a ray against batch size, one
line per distribution and leaf order, and the engine / yardstick ratio with
its spread beside it.

usage: python3 tests/bench_ratio_plot.py docs/bench/ratio.json docs/bench/ratio.png
"""
import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(src, dst):
    with open(src) as f:
        data = json.load(f)
    rows = data["rows"]
    series = {}
    for r in rows:
        series.setdefault((r["dist"], r["leaf_order"]), []).append(r)
    fig, (ax_ns, ax_ratio) = plt.subplots(1, 2, figsize=(12, 4.8))
    for (dist, order), rs in sorted(series.items()):
        rs.sort(key=lambda r: r["rays"])
        x = [r["rays"] for r in rs]
        style = "-" if order == "key" else "--"
        label = f"{dist} ({order})"
        line, = ax_ns.plot(x, [r["ns_per_ray"] for r in rs], style,
                           marker="o", label=label)
        lo = [r["ratio"] - r["ratio_min"] for r in rs]
        hi = [r["ratio_max"] - r["ratio"] for r in rs]
        ax_ratio.errorbar(x, [r["ratio"] for r in rs], yerr=[lo, hi],
                          fmt=style, marker="o", capsize=3,
                          color=line.get_color(), label=label)
    for ax in (ax_ns, ax_ratio):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("rays in the batch")
        ax.grid(True, alpha=0.3)
    ax_ns.set_ylabel("engine ns a ray (median)")
    ax_ns.set_title("Engine cost a ray against batch size")
    ax_ratio.set_ylabel("engine / yardstick (median, min..max)")
    ax_ratio.set_title("Against a 2-thread LSD sort of the same keys")
    ax_ratio.axhline(1.0, color="grey", lw=0.8)
    ax_ns.legend(fontsize=8, loc="upper right")
    fig.suptitle(data.get("device", ""), fontsize=9)
    fig.tight_layout()
    fig.savefig(dst, dpi=110)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
