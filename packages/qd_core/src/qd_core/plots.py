"""Figures of a run: the fitness heat map over the grid and the metric curves."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from qd_core.grid import GRID_SHAPE, GridShape
from smax_runtime.fileio import atomic_write_bytes


def pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only; never needs a display
    import matplotlib.pyplot as plt

    return plt


def figure_png(fig) -> bytes:
    """A figure as PNG bytes; the figure is closed."""
    plt = pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


def _save(fig, path: Path) -> None:
    atomic_write_bytes(path, figure_png(fig))


# The thesis' axes (qd_core.config.DEFAULT_DESCRIPTORS).
THESIS_AXES = ("movement share (movement / (movement + attack) actions)",
               "ally spread (mean pairwise distance / 8)")


def grid_figure(values: np.ndarray, title: str, vmin: float, vmax: float, value_format: str,
                colorbar_label: str, dark_below: float, axes: tuple[str, str] = THESIS_AXES,
                shape: GridShape = GRID_SHAPE):
    """A figure of one value per cell of a grid of `shape` (qd_core.grid: row = the second
    descriptor, col = the first, cell 0 bottom-left, `axes` their titles); every cell shows
    its index, cells with a finite value also the value. NaN or -inf cells are grey. Labels
    on cells darker than `dark_below` are white."""
    plt = pyplot()
    cols, rows = shape
    fontsize = 7 * min(1.0, 10 / max(cols, rows))  # a finer grid: smaller labels
    grid = np.asarray(values, float).reshape(rows, cols)  # index = col + cols * row
    shown = np.ma.masked_invalid(np.where(np.isfinite(grid), grid, np.nan))
    fig, ax = plt.subplots(figsize=(7.5, 6.5))
    cmap = plt.get_cmap("viridis").with_extremes(bad="#dddddd")
    image = ax.imshow(shown, origin="lower", cmap=cmap, vmin=vmin, vmax=vmax,
                      extent=(0, 1, 0, 1), aspect="equal")
    for r in range(rows):
        for c in range(cols):
            x, y = (c + 0.5) / cols, (r + 0.5) / rows
            value = grid[r, c]
            label = f"{c + cols * r}" + (
                "\n" + value_format.format(value) if np.isfinite(value) else "")
            dark = np.isfinite(value) and value < dark_below
            ax.text(x, y, label, ha="center", va="center", fontsize=fontsize,
                    color="white" if dark else "black")
    ax.set_xticks(np.linspace(0, 1, cols + 1))
    ax.set_yticks(np.linspace(0, 1, rows + 1))
    ax.tick_params(labelsize=7)
    ax.set_xlabel(axes[0])
    ax.set_ylabel(axes[1])
    ax.set_title(title)
    fig.colorbar(image, ax=ax, label=colorbar_label)
    fig.tight_layout()
    return fig


def plot_heatmap(path: Path, fitness: np.ndarray, title: str,
                 axes: tuple[str, str] = THESIS_AXES, shape: GridShape = GRID_SHAPE) -> None:
    """Fitness per cell; empty cells (-inf) in grey."""
    _save(grid_figure(fitness, title, vmin=0.0, vmax=3.0, value_format="{:.2f}",
                      colorbar_label="fitness (max 3)", dark_below=1.8, axes=axes,
                      shape=shape), path)


def grid_axes(specs) -> tuple[str, str]:
    """The axis titles of a grid over `specs` (qd_core.config.DescriptorSpec)."""
    from qd_core.config import DEFAULT_DESCRIPTORS
    from qd_core.descriptors import axis_title

    if tuple(specs) == DEFAULT_DESCRIPTORS:
        return THESIS_AXES
    x, y = (axis_title(s.name, s.low, s.high) for s in specs)
    return x, y


def named_axes(names) -> tuple[str, str]:
    """The axis titles of a grid whose descriptors are known by name only (a re-evaluation
    table's); the thesis' titles for its two, or for a table that names none."""
    from qd_core.config import DEFAULT_DESCRIPTORS
    from qd_core.descriptors import descriptor_label

    if len(names) != 2 or list(names) == [d.name for d in DEFAULT_DESCRIPTORS]:
        return THESIS_AXES
    x, y = (descriptor_label(n) for n in names)
    return x, y


def plot_curves(path: Path, rows: list[dict], title: str) -> None:
    plt = pyplot()
    steps = [r["env_steps"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, (key, label) in zip(axes, (("coverage", "coverage (%)"),
                                       ("max_fitness", "max fitness"),
                                       ("qd_score", "QD score (offset 1)"))):
        ax.plot(steps, [r[key] for r in rows], color="tab:blue")
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, path)
