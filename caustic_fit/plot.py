"""Pictures: a wall with its source and caustics, and the seed paper's figures.

matplotlib is imported inside the functions (with the Agg backend), so that importing
caustic_fit never pays for it.
"""

import math
import tomllib
from pathlib import Path

import numpy as np

from caustic_fit import errors, files, specs
from caustic_fit.optics import caustic as model

__all__ = ["draw_caustic", "load_figure", "paper_figure_files", "save_caustic_plot",
           "save_paper_figures"]

_COLORS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_caustic(ax, wall, source, result, bounces=None, rays=0, title=None):
    """Draw the wall, the source and the caustics of ``result`` on a matplotlib axes.

    Arguments:
        ax: the axes.
        wall, source: the scene (cavity frame).
        result: a ``Caustic`` of this scene.
        bounces: which bounce orders to draw (default all), 1-based.
        rays: how many rays of the highest drawn bounce to draw as thin lines.
        title: the axes title.

    Each bounce has its own colour and is fainter as its intensity r^n.
    """
    theta = np.linspace(-np.pi, np.pi, 721)
    outline = np.asarray(wall.point(theta))
    radius = float(wall.mean_radius())
    center = np.asarray(wall.pose.center)
    ax.plot(outline[:, 0], outline[:, 1], color="0.2", lw=1.2)
    bounces = bounces or range(1, result.bounces + 1)
    intensity = np.asarray(result.intensity)
    if rays:
        k = max(bounces) - 1
        pick = np.linspace(0, result.theta1.shape[0], rays, endpoint=False).astype(int)
        hits = np.asarray(result.hits[k])[pick]
        chord = np.asarray(result.chord[k])[pick, None]
        ends = hits + chord * np.asarray(result.directions[k])[pick]
        lit = np.asarray(result.lit)[pick]
        for a, b in zip(hits[lit], ends[lit]):
            ax.plot([a[0], b[0]], [a[1], b[1]], color="#7fa7d9", lw=0.4, alpha=0.6)
    for k, segments in enumerate(model.drawn_segments(result), start=1):
        if k not in bounces:
            continue
        alpha = max(0.15, float(intensity[k - 1]) / max(float(intensity.max()), 1e-12))
        color = _COLORS[(k - 1) % len(_COLORS)]
        for i, (_, pts) in enumerate(segments):
            style = "o" if np.ptp(pts, axis=0).max() < 1e-9 * radius else "-"
            ax.plot(pts[:, 0], pts[:, 1], style, color=color, lw=1.0, ms=4, alpha=alpha,
                    label=f"bounce {k}" if i == 0 else None)
    if bool(source.is_parallel):
        phi = float(source.from_angle(wall))
        tail = center + 1.45 * radius * np.array([math.cos(phi), math.sin(phi)])
        head = center + 1.1 * radius * np.array([math.cos(phi), math.sin(phi)])
        ax.annotate("", xy=head, xytext=tail,
                    arrowprops=dict(arrowstyle="->", color="#e6a100", lw=2))
    else:
        x, y = np.asarray(source.position)
        ax.plot([x], [y], "x", color="#0050d0", ms=8, mew=2)
    ax.set_aspect("equal")
    span = 1.5 * radius + float(np.linalg.norm(outline - center, axis=1).max() - radius)
    if not bool(source.is_parallel):
        span = max(span, 1.1 * float(np.linalg.norm(np.asarray(source.position) - center)))
    ax.set_xlim(center[0] - span, center[0] + span)
    ax.set_ylim(center[1] - span, center[1] + span)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)


def save_caustic_plot(path, wall, source, result):
    """Write a PNG of one scene's wall, source and caustics (atomically)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 6), dpi=120)
    draw_caustic(ax, wall, source, result)
    if result.bounces > 1:
        ax.legend(loc="upper right", fontsize=8, frameon=False)
    _save(fig, path)


def _save(fig, path):
    plt = _pyplot()
    fig.tight_layout()
    files.write_atomic(Path(path), lambda f: fig.savefig(f, format="png"))
    plt.close(fig)


def paper_figure_files():
    """The TOML files of the seed paper's figures, in figure order."""
    return sorted((specs.data_dir("model") / "scenes" / "paper").glob("fig*.toml"))


def load_figure(path):
    """Read one figure file: its title and its panels (wall, source, bounces, options)."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise errors.InputError(f"cannot read {path}: {err}") from None
    panels = []
    for i, panel in enumerate(data.get("panel", [])):
        wall = specs.wall_from_spec(panel["cavity"])
        source = specs.source_from_spec(panel["source"], wall)
        optics = panel.get("optics", {})
        panels.append({
            "label": panel.get("label", chr(ord("a") + i)),
            "wall": wall,
            "source": source,
            "bounces": int(optics.get("bounces", 1)),
            "reflectivity": float(optics.get("reflectivity", 1.0)),
            "show": panel.get("show"),
            "rays": int(panel.get("rays", 0)),
        })
    return data.get("figure", {}).get("title", Path(path).stem), panels


def save_paper_figures(out, samples=4000):
    """Draw every figure of ``model/scenes/paper/`` into ``out``; returns the PNG paths."""
    plt = _pyplot()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    theta1 = model.theta_grid(samples)
    written = []
    for path in paper_figure_files():
        title, panels = load_figure(path)
        cols = 4 if len(panels) in (4, 8) else 3
        rows = math.ceil(len(panels) / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows + 0.4), dpi=110)
        axes = np.atleast_1d(axes).ravel()
        for ax, panel in zip(axes, panels):
            result = model.caustics(
                panel["wall"], panel["source"], theta1, panel["bounces"], panel["reflectivity"]
            )
            draw_caustic(ax, panel["wall"], panel["source"], result, bounces=panel["show"],
                         rays=panel["rays"], title=f"({panel['label']}) {_describe(panel)}")
        for ax in axes[len(panels):]:
            ax.axis("off")
        fig.suptitle(title, fontsize=10)
        target = out / f"{path.stem}.png"
        _save(fig, target)
        written.append(target)
    return written


def _describe(panel):
    s = specs.source_to_dict(panel["source"], panel["wall"])
    where = (f"S = ({s['x']:g}, {s['y']:g})" if s["kind"] == "point"
             else f"from {s['from_deg']:g} deg")
    shown = panel["show"] or list(range(1, panel["bounces"] + 1))
    bounces = f"{min(shown)}-{max(shown)}" if len(shown) > 1 else f"{shown[0]}"
    return f"{where}, bounce {bounces}"
