"""Text and markdown tables of an evaluation (monodist.evaluate.EvalResult).

The text table is for a terminal: per class, every range bin of the chosen method. The markdown
tables repeat the paper's Table 1 (overall metrics) and Table 2 (AbsRel per range) with the
paper's published figures beside every method measured on the same boxes.
"""

from __future__ import annotations

from collections.abc import Mapping

from monodist.depth.metrics import METRIC_KEYS
from monodist.evaluate import (
    PAPER_BIN_ABS_REL,
    PAPER_FIGURES,
    RESAMPLES,
    SEQUENCE_BLOCK,
    VEHICLE_GROUP,
    EvalResult,
)

_HEADERS = {
    "abs_rel": "AbsRel",
    "sq_rel": "SqRel",
    "rmse": "RMSE",
    "rmse_log": "RMSElog",
    "mae": "MAE",
    "delta1": "d<1.25",
    "delta2": "d<1.25^2",
    "delta3": "d<1.25^3",
    "coverage90": "cover90",
    "width90_rel": "width90",
}
INTERVAL_KEYS = ("coverage90", "width90_rel")
_DIGITS = {"rmse": 2, "mae": 2}


def _fmt(key: str, value: float | int | None) -> str:
    if value is None:
        return "-"
    return f"{value:.{_DIGITS.get(key, 3)}f}"


def summary_line(result: EvalResult) -> str:
    c = result.config
    what = "ground-truth boxes" if c.gt_boxes else f"model {c.model}"
    return (
        f"monodist eval: {result.frames} frames ({result.layout} layout) in "
        f"{result.seconds:.1f} s, {what}, distance {c.distance}, 0 < z <= {c.max_depth_m:g} m"
    )


def distance_table(result: EvalResult, euclidean: bool = False) -> str:
    """Per class and range bin: n and every metric of the chosen method."""
    metrics = result.distance(result.config.distance, euclidean)
    truth = "Euclidean distance of the label's (x, y, z)" if euclidean else "the label's depth z"
    first = next(iter(metrics.values()), {}).get("all", {})
    keys = METRIC_KEYS + tuple(k for k in INTERVAL_KEYS if k in first)
    head = f"{'class':<11}{'range':<7}{'n':>6}" + "".join(f"{_HEADERS[k]:>10}" for k in keys)
    lines = [f"Distance ({result.config.distance}) against {truth}", head]
    for group, entry in metrics.items():
        rows = {"all": entry["all"], **entry["bins"]}
        if euclidean:
            rows = {"all": entry["all"]}
        for i, (name, m) in enumerate(rows.items()):
            label = group if i == 0 else ""
            cells = "".join(f"{_fmt(k, m[k]):>10}" for k in keys)
            lines.append(f"{label:<11}{name:<7}{m['n']:>6}{cells}")
    if len(keys) > len(METRIC_KEYS):
        lines.append(
            "cover90: share of true values inside the 90 % interval; width90: its median width "
            "over the true value"
        )
    if not result.config.gt_boxes:
        matched = {g: m["all"]["n"] for g, m in metrics.items()}
        lines.append(
            "matched labelled boxes (IoU >= 0.5): "
            + ", ".join(f"{g} {matched[g]}/{result.n_labelled[g]}" for g in metrics)
        )
    return "\n".join(lines)


def _interval(bounds: list[float] | None) -> str:
    return "-" if bounds is None else f"[{bounds[0]:.3f}, {bounds[1]:.3f}]"


def detection_table(detection: Mapping[str, Mapping]) -> str:
    """AP per class, with the 95 % bootstrap intervals when `eval --intervals` computed them."""
    intervals = any("ap50_interval" in entry for entry in detection.values())
    header = f"{'class':<11}{'n_gt':>6}{'AP50':>8}{'AP70':>8}"
    lines = [
        "Detection AP (all-point interpolation, DontCare ignored)",
        header + (f"{'AP50 95 %':>18}{'AP70 95 %':>18}" if intervals else ""),
    ]
    for group, entry in detection.items():
        line = (
            f"{group:<11}{entry['n_gt']:>6}{_fmt('ap', entry['ap50']):>8}"
            f"{_fmt('ap', entry['ap70']):>8}"
        )
        if intervals:
            line += f"{_interval(entry.get('ap50_interval')):>18}"
            line += f"{_interval(entry.get('ap70_interval')):>18}"
        lines.append(line)
    if intervals:
        lines.append(_INTERVALS_NOTE)
    return "\n".join(lines)


_INTERVALS_NOTE = (
    f"95 %: bootstrap of the frames ({RESAMPLES:,} resamples; sequences in blocks of "
    f"{SEQUENCE_BLOCK} frames); frames of one drive are alike, so chance moves AP at least "
    "this much"
)


def _methods_in_order(result: EvalResult) -> list[str]:
    """The chosen method first after pinhole (the paper's baseline), then the others."""
    names = list(result.samples.pred_depth)
    first = ["pinhole", result.config.distance]
    return list(dict.fromkeys([n for n in first if n in names] + names))


def paper_tables(result: EvalResult) -> str:
    """Markdown: the paper's Table 1 and Table 2 forms, for Car (else the vehicle group)."""
    group = "Car" if "Car" in result.groups else VEHICLE_GROUP
    if group not in result.groups:
        return ""
    boxes = "ground-truth" if result.config.gt_boxes else "matched detected"
    per_method = {m: result.distance(m)[group] for m in _methods_in_order(result)}
    keys = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")
    t1 = [
        f"Table 1 form: {group}, {boxes} boxes, 0 < z <= {result.config.max_depth_m:g} m",
        "",
        "| method | n | " + " | ".join(_HEADERS[k] for k in keys) + " |",
        "|---|---:|" + "---:|" * len(keys),
        "| paper (published, its own test set) | - | "
        + " | ".join(_fmt(k, PAPER_FIGURES.get(k)) for k in keys)
        + " |",
    ]
    for method, entry in per_method.items():
        m = entry["all"]
        t1.append(f"| {method} | {m['n']} | " + " | ".join(_fmt(k, m[k]) for k in keys) + " |")
    bins = ("0-10", "10-20", ">20", "20-40", "40-80")
    t2 = [
        f"Table 2 form: {group} AbsRel per range of the true depth",
        "",
        "| method | " + " | ".join(f"{b} m" for b in bins) + " |",
        "|---|" + "---:|" * len(bins),
        "| paper (published) | "
        + " | ".join(_fmt("abs_rel", PAPER_BIN_ABS_REL.get(b)) for b in bins)
        + " |",
    ]
    for method, entry in per_method.items():
        cells = [
            f"{_fmt('abs_rel', entry['bins'][b]['abs_rel'])} ({entry['bins'][b]['n']})"
            for b in bins
        ]
        t2.append(f"| {method} | " + " | ".join(cells) + " |")
    t2.append("")
    t2.append("(n) boxes per range.")
    return "\n".join(t1) + "\n\n" + "\n".join(t2)


def tracking_table(result: EvalResult) -> str:
    """Per class: MOTA, IDF1, ID switches; smoothed against per-frame depth on the tracked
    boxes; closing-speed RMSE."""
    t = result.tracking
    if t is None:
        return ""
    report = t.to_json()
    lines = [
        "Tracking (labelled tracks against confirmed tracks, IoU 0.5)",
        f"{'class':<11}{'n_gt':>7}{'MOTA':>8}{'IDF1':>8}{'IDsw':>6}{'AbsRel':>9}{'smoothed':>10}"
        f"{'speed RMSE':>12}{'<=30 m':>9}",
    ]
    for group in result.groups:
        mot, speed = report["tracking"][group], report["closing_speed"][group]
        frame = t.depth_metrics(group, smoothed=False)["all"]["abs_rel"]
        smooth = t.depth_metrics(group)["all"]["abs_rel"]
        lines.append(
            f"{group:<11}{mot['n_gt']:>7}{_fmt('', mot['mota']):>8}{_fmt('', mot['idf1']):>8}"
            f"{mot['id_switches']:>6}{_fmt('', frame):>9}{_fmt('', smooth):>10}"
            f"{_fmt('rmse', speed['rmse_mps']):>12}{_fmt('rmse', speed['rmse_mps_within_30m']):>9}"
        )
    lines.append(
        "AbsRel: per-frame and smoothed depth of the same tracked boxes; speed RMSE in m/s "
        "against the labelled track's z differences"
    )
    if t.intervals:
        shown = "; ".join(
            f"{g} MOTA {_interval(v['mota'])}, IDF1 {_interval(v['idf1'])}"
            for g, v in t.intervals.items()
        )
        lines.append(f"95 % (bootstrap, blocks of {SEQUENCE_BLOCK} frames): {shown}")
    return "\n".join(lines)


def full_report(result: EvalResult) -> str:
    parts = [summary_line(result)]
    if result.detection is not None:
        parts.append(detection_table(result.detection))
    parts.append(tracking_table(result))
    parts += [distance_table(result), distance_table(result, euclidean=True), paper_tables(result)]
    return "\n\n".join(p for p in parts if p)
