"""PNG plots of an evaluation, drawn with matplotlib (the optional extra `monodist[plots]`).

- `distance_error.png`: relative depth error (Z / z - 1) against the true depth z, one panel per
  distance method, with the median and the 10-90 % band per 5 m: where each method goes wrong.
- `abs_rel_per_bin.png`: AbsRel per range bin, bars per method, the paper's published figures
  beside them.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np

from monodist.errors import MonodistError
from monodist.evaluate import PAPER_BIN_ABS_REL, VEHICLE_GROUP, EvalResult

BINS = ("0-10", "10-20", "20-40", "40-80", ">20")


def pyplot() -> Any:
    """matplotlib's pyplot on the file-only backend; MonodistError if it is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only, never a window
        import matplotlib.pyplot as plt
    except ImportError:
        raise MonodistError(
            "--plots needs matplotlib: pip install 'monodist[plots]'", exit_code=2
        ) from None
    return plt


def write_plots(result: EvalResult, out_dir: Path) -> list[Path]:
    """Write the plots into out_dir (created); returns their paths."""
    plt = pyplot()
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise MonodistError(f"cannot create the plots folder ({error})", path=out_dir) from None
    group = "Car" if "Car" in result.groups else VEHICLE_GROUP
    if group not in result.groups:
        group = result.groups[0]
    methods = list(result.samples.pred_depth)
    paths = [
        _error_plot(plt, result, group, methods, out_dir / "distance_error.png"),
        _bin_plot(plt, result, group, methods, out_dir / "abs_rel_per_bin.png"),
    ]
    if any(result.samples.depth_quantiles(group, m) is not None for m in methods):
        paths.append(_reliability_plot(plt, result, group, methods, out_dir / "reliability.png"))
    return paths


def _reliability_plot(
    plt: Any, result: EvalResult, group: str, methods: list[str], path: Path
) -> Path:
    """Observed against nominal coverage of each method's depth intervals (ideal: diagonal)."""
    fig, ax = plt.subplots(figsize=(4.6, 4.4))
    ax.plot([0.4, 1], [0.4, 1], color="grey", lw=1, ls="--", label="ideal")
    for method in methods:
        levels = result.reliability(method).get(group)
        if levels:
            ax.plot([float(k) for k in levels], list(levels.values()), marker="o", label=method)
    ax.set(xlim=(0.4, 1), ylim=(0.4, 1), xlabel="nominal coverage", ylabel="observed coverage")
    ax.set_title(f"{group}: depth intervals ({_boxes(result)})", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _error_plot(plt: Any, result: EvalResult, group: str, methods: list[str], path: Path) -> Path:
    max_depth = result.config.max_depth_m
    fig, axes = plt.subplots(1, len(methods), figsize=(4 * len(methods), 3.6), sharey=True)
    axes = np.atleast_1d(axes)
    edges = np.arange(0, max_depth + 5, 5.0)
    for ax, method in zip(axes, methods, strict=True):
        pred, truth = result.samples.arrays(group, method)
        keep = (truth > 0) & (truth <= max_depth)
        pred, truth = pred[keep], truth[keep]
        rel = np.clip(np.nan_to_num(pred / truth - 1, nan=1.0, posinf=1.0), -1, 1)
        ax.scatter(truth, rel, s=3, alpha=0.25, color="tab:blue", linewidths=0)
        centres, median, lo, hi = [], [], [], []
        for a, b in itertools.pairwise(edges):
            sel = (truth > a) & (truth <= b)
            if sel.sum() >= 5:
                centres.append((a + b) / 2)
                q10, q50, q90 = np.percentile(rel[sel], [10, 50, 90])
                median.append(q50)
                lo.append(q10)
                hi.append(q90)
        ax.fill_between(centres, lo, hi, color="tab:orange", alpha=0.3, label="10-90 %")
        ax.plot(centres, median, color="tab:red", label="median")
        ax.axhline(0, color="black", linewidth=0.8)
        ax.set_title(f"{method} (n {len(truth)})")
        ax.set_xlabel("true depth z (m)")
        ax.set_xlim(0, max_depth)
        ax.set_ylim(-1, 1)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("relative error Z / z - 1")
    axes[0].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"{group}: depth error against true depth ({_boxes(result)})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _bin_plot(plt: Any, result: EvalResult, group: str, methods: list[str], path: Path) -> Path:
    series = {"paper (published)": [PAPER_BIN_ABS_REL.get(b, np.nan) for b in BINS]}
    for method in methods:
        bins = result.distance(method)[group]["bins"]
        series[method] = [
            np.nan if bins[b]["abs_rel"] is None else bins[b]["abs_rel"] for b in BINS
        ]
    fig, ax = plt.subplots(figsize=(8, 3.8))
    width = 0.8 / len(series)
    x = np.arange(len(BINS))
    for i, (name, values) in enumerate(series.items()):
        ax.bar(x + (i - (len(series) - 1) / 2) * width, values, width, label=name)
    ax.set_xticks(x, [f"{b} m" for b in BINS])
    ax.set_ylabel("AbsRel (lower is better)")
    ax.set_title(f"{group}: AbsRel per range of the true depth ({_boxes(result)})")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _boxes(result: EvalResult) -> str:
    return "ground-truth boxes" if result.config.gt_boxes else "matched detections"
