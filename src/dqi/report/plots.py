"""All of the project's drawing: each function takes plain data, writes one PNG and returns its path.

Figures are built with `matplotlib.figure.Figure` and saved through its Agg canvas, never with
pyplot, so importing or calling this module changes no global matplotlib state (no backend
switch, no figure left open) and works on machines without a display.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from dqi._util.files import atomic_path

# Colours of the paper's four artifacts, then matplotlib's cycle for the rest.
_COLOURS = {"brighten": "#e6a100", "darken": "#3b3b98", "fog": "#7f8c8d", "speed": "#c0392b",
            "noise": "#16a085", "jpeg": "#8e44ad", "rain": "#2980b9", "low_light": "#2c3e50"}
_DPI = 100


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=_DPI, layout="constrained")


def _save(figure, path: str | Path) -> Path:
    path = Path(path)
    with atomic_path(path) as temp:
        figure.savefig(temp, format="png")
    return path


def artifact_trends(levels: Mapping[str, Mapping[str, Sequence[float]]], path: str | Path, *,
                    title: str = "DQI under synthetic artifacts") -> Path:
    """Mean DQI per artifact level, one panel per artifact, as the paper's Fig. 15-17.

    Args:
        levels: artifact name -> columns `level`, `dqi_mean`, `dqi_std`, and optionally
            `pred_mean` (predicted DQI) and `map50` (dataset mAP@0.5, drawn on a second axis).
        path: PNG file to write.
    """
    names = list(levels)
    columns = min(4, max(1, len(names)))
    rows = int(np.ceil(len(names) / columns)) if names else 1
    figure = _figure(3.4 * columns, 2.8 * rows)
    axes = np.atleast_1d(figure.subplots(rows, columns, squeeze=False)).ravel()
    for axis, name in zip(axes, names):
        data = levels[name]
        x = np.asarray(data["level"], float)
        mean = np.asarray(data["dqi_mean"], float)
        colour = _COLOURS.get(name, "#333333")
        axis.plot(x, mean, "o-", color=colour, label="DQI")
        if "dqi_std" in data:
            std = np.asarray(data["dqi_std"], float)
            axis.fill_between(x, mean - std, mean + std, color=colour, alpha=0.15, linewidth=0)
        if "pred_mean" in data and np.isfinite(np.asarray(data["pred_mean"], float)).any():
            axis.plot(x, np.asarray(data["pred_mean"], float), "s--", color="black", label="predicted", markersize=4)
        if "map50" in data and np.isfinite(np.asarray(data["map50"], float)).any():
            twin = axis.twinx()
            twin.plot(x, np.asarray(data["map50"], float), "^:", color="#27ae60", markersize=4, label="mAP@0.5")
            twin.set_ylim(0, 1.05)
            twin.set_ylabel("mAP@0.5", color="#27ae60")
        axis.set_title(name)
        axis.set_xlabel("artifact coefficient")
        axis.set_ylabel("mean DQI")
        axis.grid(alpha=0.3)
        axis.legend(loc="best", fontsize=7)
    for axis in axes[len(names):]:
        axis.set_visible(False)
    figure.suptitle(title)
    return _save(figure, path)


def histograms(groups: Mapping[str, Sequence[float]], path: str | Path, *, title: str = "DQI distribution",
               bins: int = 30, xlabel: str = "DQI") -> Path:
    """Overlaid histograms of DQI per group (dataset or attribute value), mean and std in the legend (Fig. 12-14)."""
    figure = _figure(6.4, 3.6)
    axis = figure.subplots()
    finite = [np.asarray(v, float)[np.isfinite(np.asarray(v, float))] for v in groups.values()]
    values = np.concatenate(finite) if finite else np.zeros(0)
    edges = np.histogram_bin_edges(values, bins=bins) if values.size else bins
    for (name, _), data in zip(groups.items(), finite):
        if data.size == 0:
            continue
        axis.hist(data, bins=edges, alpha=0.55, label=f"{name}: mean {data.mean():.2f}, std {data.std():.2f}, "
                                                       f"n={data.size}")
    axis.set_xlabel(xlabel)
    axis.set_ylabel("frames")
    axis.set_title(title)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7)
    return _save(figure, path)


def group_means(names: Sequence[str], means: Sequence[float], stds: Sequence[float], path: str | Path, *,
                title: str, ylabel: str = "mean DQI") -> Path:
    """Bar chart of the mean (error bar: std) of DQI per attribute value."""
    figure = _figure(max(3.5, 0.8 * len(names) + 1.5), 3.2)
    axis = figure.subplots()
    positions = np.arange(len(names))
    axis.bar(positions, means, yerr=stds, capsize=3, color="#4a78a8")
    axis.set_xticks(positions, [str(n) for n in names], rotation=30 if len(names) > 4 else 0, ha="right"
                    if len(names) > 4 else "center")
    axis.set_ylabel(ylabel)
    axis.set_title(title)
    axis.grid(alpha=0.3, axis="y")
    return _save(figure, path)


def scatter(x: Sequence[float], y: Sequence[float], path: str | Path, *, xlabel: str, ylabel: str,
            title: str = "", note: str = "") -> Path:
    """Scatter plot of two per-frame quantities with a text note (e.g. SRCC and PLCC)."""
    figure = _figure(4.2, 3.6)
    axis = figure.subplots()
    axis.scatter(np.asarray(x, float), np.asarray(y, float), s=10, alpha=0.6, color="#34495e", linewidths=0)
    axis.set_xlabel(xlabel)
    axis.set_ylabel(ylabel)
    axis.set_title(title)
    axis.grid(alpha=0.3)
    if note:
        axis.text(0.02, 0.98, note, transform=axis.transAxes, va="top", fontsize=8,
                  bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"})
    return _save(figure, path)


def image_grid(panels: Sequence[Mapping], path: str | Path, *, title: str = "") -> Path:
    """Frames with their saliency maps, boxes and DQI (the paper's Fig. 9-11), one row per frame.

    Args:
        panels: per frame, a mapping with `image` (RGB uint8 (H, W, 3)), `saliency` (float (H, W)
            in [0, 1]), `caption` (str), and optionally `boxes` ((N, 4) xyxy pixels) and `labels`.
        path: PNG file to write.
    """
    rows = max(1, len(panels))
    aspect = 0.35
    if panels:
        h, w = np.asarray(panels[0]["image"]).shape[:2]
        aspect = h / max(1, w)
    figure = _figure(9.0, 0.3 + rows * 4.5 * aspect + 0.3 * rows)
    axes = figure.subplots(rows, 2, squeeze=False)
    for (left, right), panel in zip(axes, panels):
        left.imshow(panel["image"])
        boxes = np.asarray(panel.get("boxes", np.zeros((0, 4))), float).reshape(-1, 4)
        labels = list(panel.get("labels", [""] * len(boxes)))
        for (x1, y1, x2, y2), label in zip(boxes, labels):
            from matplotlib.patches import Rectangle

            left.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, edgecolor="#00ff66", linewidth=1))
            if label and len(boxes) <= 15:  # more labels than that only hide the image
                left.text(x1, y1, str(label), color="#00ff66", fontsize=5, va="bottom")
        left.set_title(panel.get("caption", ""), fontsize=8)
        right.imshow(np.asarray(panel["saliency"], float), cmap="gray", vmin=0, vmax=1)
        right.set_title("fine-grained saliency", fontsize=8)
        for axis in (left, right):
            axis.set_axis_off()
    for left, right in axes[len(panels):]:
        left.set_axis_off()
        right.set_axis_off()
    if title:
        figure.suptitle(title)
    return _save(figure, path)


def drive_timeline(timestamps: Sequence[float], series: Mapping[str, Sequence[float]], path: str | Path, *,
                   thresholds: Mapping[str, float] | None = None,
                   alarms: Mapping[str, Sequence[tuple[float, float]]] | None = None,
                   episodes: Sequence[tuple[float, float, str, bool]] = (), failing: Sequence[bool] | None = None,
                   ylabel: str = "score", title: str = "") -> Path:
    """One drive over time, a panel per predictor (each on its own scale): its smoothed score, its threshold
    (dashed) and its alarms (a bar along the panel's foot); in every panel the episodes shaded (red: the
    detector failed during it; grey: a scheduled episode it survived) and the failing frames (F1 < 0.5) as ticks
    along the top. Good: alarm bars that begin soon after each red stretch begins, and none elsewhere.

    Args:
        series: name -> score per frame; thresholds, alarms: name -> threshold, (start s, end s) alarm spans.
        episodes: (start s, end s, kind, failed) per episode.
    """
    colours = ("#2471a3", "#27ae60", "#8e44ad", "#d35400", "#16a085")
    names = list(series)
    figure = _figure(9.0, 0.9 + 1.5 * max(1, len(names)))
    axes = figure.subplots(max(1, len(names)), 1, sharex=True, squeeze=False)[:, 0]
    t = np.asarray(timestamps, float)
    bad = np.asarray(failing, bool) if failing is not None else None
    for number, (axis, name) in enumerate(zip(axes, names)):
        colour = colours[number % len(colours)]
        for start, end, kind, failed in episodes:
            axis.axvspan(start, end, color="#e74c3c" if failed else "#95a5a6", alpha=0.15, linewidth=0)
            if number == 0:
                axis.text(start, 1.0, f" {kind}", transform=axis.get_xaxis_transform(), fontsize=7, va="bottom")
        if bad is not None and bad.any():
            axis.plot(t[bad], np.full(int(bad.sum()), 0.97), "|", color="#c0392b", markersize=5,
                      transform=axis.get_xaxis_transform(), label="failing frame" if number == 0 else None)
        axis.plot(t, np.asarray(series[name], float), color=colour, linewidth=1.2, label=name)
        if thresholds and name in thresholds:
            axis.axhline(thresholds[name], color=colour, linewidth=1, linestyle="--", label="threshold")
        for index, (start, end) in enumerate((alarms or {}).get(name, ())):
            axis.axvspan(start, end, ymin=0.0, ymax=0.07, color=colour, linewidth=0,
                         label="alarm" if index == 0 else None)
        axis.set_ylabel(name, fontsize=8)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=7, loc="lower left", ncol=4)
    axes[-1].set_xlabel(f"time (s); {ylabel} per panel; red: failure episodes, grey: survived; good: alarms "
                        "soon after each red start, none elsewhere", fontsize=8)
    if title:
        figure.suptitle(title)
    return _save(figure, path)


def frame_strip(images: Sequence[np.ndarray], titles: Sequence[str], path: str | Path, *, columns: int = 3) -> Path:
    """Frames (RGB uint8 (H, W, 3)) in a grid of `columns`, each under its title: a monitored video's moments."""
    count = max(1, len(images))
    columns = min(columns, count)
    rows = -(-count // columns)
    aspect = 0.35
    if images:
        h, w = np.asarray(images[0]).shape[:2]
        aspect = h / max(1, w)
    figure = _figure(9.0, 0.2 + rows * (9.0 / columns * aspect + 0.3))
    axes = figure.subplots(rows, columns, squeeze=False).ravel()
    for axis, image, title in zip(axes, images, titles):
        axis.imshow(image)
        axis.set_title(title, fontsize=8)
    for axis in axes:
        axis.set_axis_off()
    return _save(figure, path)


def training_curves(epochs: Sequence[int], series: Mapping[str, Sequence[float]], path: str | Path, *,
                    title: str = "training") -> Path:
    """Per-epoch curves of a training run (loss on the left, correlation metrics on the right)."""
    figure = _figure(8.0, 3.0)
    loss_axis, metric_axis = figure.subplots(1, 2)
    x = np.asarray(epochs, float)
    for name, values in series.items():
        axis = loss_axis if ("loss" in name or "rmse" in name) else metric_axis
        axis.plot(x, np.asarray(values, float), "o-", markersize=3, label=name)
    for axis, ylabel in ((loss_axis, "loss / RMSE"), (metric_axis, "metric")):
        axis.set_xlabel("epoch")
        axis.set_ylabel(ylabel)
        axis.grid(alpha=0.3)
        if axis.get_legend_handles_labels()[0]:
            axis.legend(fontsize=7)
    figure.suptitle(title)
    return _save(figure, path)


def monitor_timeline(timestamps: Sequence[float], raw: Sequence[float], smoothed: Sequence[float],
                     alarm: Sequence[bool], path: str | Path, *, threshold: float | None = None,
                     ylabel: str = "predicted DQI", title: str = "") -> Path:
    """A monitored stream: the raw (grey) and smoothed (green) score per frame against time (s), the threshold
    (orange) and the frames under alarm shaded red."""
    figure = _figure(8.0, 2.8)
    axis = figure.subplots()
    t = np.asarray(timestamps, float)
    axis.plot(t, np.asarray(raw, float), color="#999999", linewidth=1, label="per frame")
    axis.plot(t, np.asarray(smoothed, float), color="#27ae60", linewidth=2, label="smoothed")
    if threshold is not None:
        axis.axhline(threshold, color="#e67e22", linewidth=1.5, linestyle="--", label=f"threshold {threshold:.3g}")
    flags = np.asarray(alarm, bool)
    if flags.any():
        step = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
        axis.fill_between(t, 0, 1, where=flags, transform=axis.get_xaxis_transform(), color="#e74c3c", alpha=0.2,
                          step="mid", linewidth=0, label="alarm")
        axis.set_xlim(t[0] - step / 2, t[-1] + step / 2)
    axis.set_xlabel("time (s)")
    axis.set_ylabel(ylabel)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7, loc="best")
    if title:
        axis.set_title(title)
    return _save(figure, path)
