"""Where a benchmark's report goes: ``<out_dir>/<name>.json`` and, given, its figure."""
from __future__ import annotations

import json
import os
from typing import Callable


def device_name(device) -> str:
    """The model of ``device`` as Warp reports it ("NVIDIA H200", "CPU"): reports name the
    card beside the alias ("cuda:0"), which says nothing about which GPU gave a figure."""
    import warp as wp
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
