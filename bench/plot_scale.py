"""Plot bench_scale.py's figures against N, one line per saved output.

Run by hand:  python bench/plot_scale.py before=before.txt after=after.txt --out scaling.png

Each file is what bench_scale.py printed (its markdown table is read back).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

PANELS = [("stored ep/s", "episodes stored / s"), ("ack p99 ms", "insert ack p99 (ms)"),
          ("sample p99 ms", "learner sample p99 (ms)"),
          ("fan-out p99 ms", "weights fan-out p99 (ms)"),
          ("replay CPU ms/ep", "replay CPU ms / episode"), ("replay RSS MB", "replay RSS (MB)")]


def read_table(path: Path) -> list[dict[str, float]]:
    lines = [ln for ln in path.read_text().splitlines() if ln.startswith("|")]
    if len(lines) < 3:
        raise SystemExit(f"{path}: no bench_scale table in it")
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = []
    for ln in lines[2:]:
        cells = [c.strip() for c in ln.strip("|").split("|")]
        rows.append({h: float(c) for h, c in zip(head, cells, strict=True)})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="LABEL=FILE")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for run in args.runs:
        label, _, file = run.partition("=")
        if not file:
            p.error(f"{run!r}: expected LABEL=FILE")
        rows = read_table(Path(file))
        for ax, (column, title) in zip(axes.flat, PANELS, strict=True):
            pts = [(r["N"], r[column]) for r in rows if not math.isnan(r[column])]
            ax.plot([n for n, _ in pts], [v for _, v in pts], marker="o", label=label)
            ax.set_title(title)
    for ax in axes.flat:
        ax.set_xscale("log", base=2)
        ax.set_xlabel("actors (Zenoh sessions)")
        ax.grid(alpha=0.3)
    for ax in axes.flat[1:5]:
        ax.set_yscale("log")
    axes.flat[0].legend()
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
