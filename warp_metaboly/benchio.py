"""Where a benchmark's report goes: ``<out_dir>/<name>.json`` and, given, its figure."""
from __future__ import annotations

import json
import os
from typing import Callable


def device_name(device) -> str:
    """The model of ``device`` as Warp reports it ("NVIDIA H200", "CPU"): reports name the
    card beside the alias ("cuda:0"), which says nothing about which GPU gave a figure."""
    import warp as wp      # only to name a device: the figures that label one do not load it
    return wp.get_device(device).name


def device_label(report: dict) -> str:
    """"cuda:0 (NVIDIA H200)" for a figure's title: the alias and, where recorded, the card."""
    name = report.get("device_name")
    return f"{report['device']} ({name})" if name and name != report["device"] else report["device"]


def save_report(out_dir: str | None, name: str, report: dict,
                figure: Callable[[dict, str], str] | None = None) -> None:
    """Write ``report`` as JSON (non-JSON values as str) and ``figure(report, path)`` as PNG."""
    if out_dir is None:
        return
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, f"{name}.json"), "w", encoding="utf-8") as f:
        json.dump(report, f, indent=1, default=str)
    if figure is not None:
        figure(report, os.path.join(out_dir, f"{name}.png"))


def declutter(fig, labels, offsets=((3, 3), (3, -10), (-20, 3), (-20, -10), (3, 12),
                                    (-10, 12), (8, -3), (-30, -3))) -> int:
    """Place each point label (``Axes.annotate`` in offset points) at the first of
    ``offsets`` where it stays inside its axes and overlaps no label placed before it; a
    label with no free place is hidden (the line's other labels still tell its values).
    Returns the number hidden. The labels are kept out of the layout engine's reckoning, so
    the axes do not move after they are placed."""
    for t in labels:
        t.set_in_layout(False)
    if fig.canvas is None or not hasattr(fig.canvas, "get_renderer"):
        from matplotlib.backends.backend_agg import FigureCanvasAgg   # a figure without a canvas
        FigureCanvasAgg(fig)
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    placed, hidden = [], 0
    for t in labels:
        box = t.axes.get_window_extent(r)
        for off in offsets:
            t.xyann = off
            bb = t.get_window_extent(r)
            inside = (bb.x0 >= box.x0 and bb.x1 <= box.x1 and bb.y0 >= box.y0
                      and bb.y1 <= box.y1)
            if inside and not any(bb.overlaps(p) for p in placed):
                placed.append(bb)
                break
        else:
            t.set_visible(False)
            hidden += 1
    return hidden


def store_device_label(attrs, devices=None) -> str:
    """The devices that computed a store, for a figure's title: the per-point ``devices``
    (a sweep store's ``device`` array; empty entries are points not computed) where given,
    else the store's ``device`` attribute, with the card's model where the attrs record it
    (``device_name``); "device not recorded" when neither says."""
    names = []
    if devices is not None:
        names = sorted({str(v) for v in devices if str(v)})
    if not names and attrs.get("device"):
        names = [str(attrs["device"])]
    if not names:
        return "device not recorded"
    label = ", ".join(names)
    model = attrs.get("device_name")
    return f"{label} ({model})" if model and model not in names else label
