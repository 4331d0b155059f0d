"""Export a telemetry recording: CSV, and a plot (PNG; needs the ``plots`` extra, matplotlib)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stewartd.errors import require_matplotlib
from stewartd.files import open_regular
from stewartd.interfaces.recording import (
    TelemetryValueError,
    _as_recording,
    column_names,
)


def export_csv(recording_or_path, out_path) -> Path:
    """Write one CSV row per cycle: a header line of :func:`column_names` for each recorded
    field in schema order, then the values. Floats are written in the shortest form that reads
    back to the same value of their dtype (float64 exactly, float32 to float32); a value never
    recorded is ``nan``. Returns ``Path(out_path)``."""
    rec = _as_recording(recording_or_path)
    header: list[str] = []
    columns: list[np.ndarray] = []
    for name, a in rec.arrays.items():
        header.extend(column_names(name))
        columns.append(a.astype(str))  # numpy's shortest round-trip repr, per dtype
    n = len(rec)
    table = np.concatenate(columns, axis=1) if columns else np.empty((n, 0), dtype=str)
    out = Path(out_path)
    with open_regular(out, "w", encoding="utf-8", newline="") as fh:  # never a FIFO: it blocks
        fh.write(",".join(header) + "\n")
        for row in table.tolist():
            fh.write(",".join(row) + "\n")
    return out


def plot_recording(recording_or_path, png_path, title: str | None = None) -> Path:
    """Write a PNG of the recording against time: leg lengths (desired dashed, measured solid,
    one colour per leg), valve commands and pressures (chamber A solid, B dashed, supply and
    return in grey), one panel each for the fields that were recorded. Time is ``t_s`` when
    recorded, else the cycle index. Headless (matplotlib's Agg canvas, imported here).

    Raises
    ------
    TelemetryValueError
        If the recording has no cycles or none of ``y_d``, ``y_m``, ``valve_v``,
        ``pressures_pa``.
    """
    Figure, FigureCanvasAgg = require_matplotlib("plotting a recording")

    rec = _as_recording(recording_or_path)
    arrays = rec.arrays
    if len(rec) == 0:
        raise TelemetryValueError(f"{rec.path}: no cycles to plot")
    panels = []
    if "y_d" in arrays or "y_m" in arrays:
        panels.append("legs")
    if "valve_v" in arrays:
        panels.append("valves")
    if "pressures_pa" in arrays:
        panels.append("pressures")
    if not panels:
        raise TelemetryValueError(f"{rec.path}: none of y_d, y_m, valve_v, pressures_pa was "
                                  f"recorded; nothing to plot")
    if "t_s" in arrays:
        t, xlabel = arrays["t_s"][:, 0], "time [s]"
    else:
        t, xlabel = np.arange(len(rec)), "cycle"
    colours = [f"C{k}" for k in range(6)]

    fig = Figure(figsize=(9.0, 2.8 * len(panels) + 0.8), dpi=120)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, panel in zip(axes, panels):
        if panel == "legs":
            for k in range(6):
                if "y_m" in arrays:
                    ax.plot(t, arrays["y_m"][:, k], color=colours[k], linewidth=1.0,
                            label=f"leg {k + 1} measured")
                if "y_d" in arrays:
                    ax.plot(t, arrays["y_d"][:, k], color=colours[k], linewidth=1.0,
                            linestyle="--", label=f"leg {k + 1} desired")
            ax.set_ylabel("leg length [m]")
        elif panel == "valves":
            for k in range(6):
                ax.plot(t, arrays["valve_v"][:, k], color=colours[k], linewidth=0.8,
                        label=f"valve {k + 1}")
            ax.set_ylabel("valve command [V]")
        else:
            p = arrays["pressures_pa"].astype(float) * 1e-6
            for k in range(6):
                ax.plot(t, p[:, 2 * k], color=colours[k], linewidth=0.8, label=f"A{k + 1}")
                ax.plot(t, p[:, 2 * k + 1], color=colours[k], linewidth=0.8, linestyle="--",
                        label=f"B{k + 1}")
            ax.plot(t, p[:, 12], color="black", linewidth=1.2, label="supply")
            ax.plot(t, p[:, 13], color="grey", linewidth=1.2, label="return")
            ax.set_ylabel("pressure [MPa, gauge]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="x-small", ncol=2)
    axes[-1].set_xlabel(xlabel)
    if title is None:
        title = f"{rec.path.name} (config {rec.config_sha256[:12]})"
        if rec.truncated:
            title += ", truncated"
    fig.suptitle(title)
    fig.tight_layout()
    out = Path(png_path)
    with open_regular(out, "wb") as fh:
        fig.savefig(fh, format="png")
    return out


