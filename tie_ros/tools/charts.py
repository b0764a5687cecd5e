"""Pictures of rollouts and benchmark results (matplotlib, Agg backend, PNG/GIF)."""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from tie_ros.core.constraints import SceneConstraints

os.environ.setdefault("MPLCONFIGDIR", str(Path(__file__).resolve().parents[2] / ".cache" / "matplotlib"))


def _plt():
    # matplotlib (about a second to import) only when a chart is drawn, Agg chosen before pyplot loads
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _scatter(ax, points, material, lower, upper, title):
    ax.scatter(points[:, 0], points[:, 1], points[:, 2], c=material, cmap="coolwarm", s=4,
               vmin=0, vmax=max(1, int(material.max())), depthshade=False)
    ax.set_xlim(lower[0], upper[0])
    ax.set_ylim(lower[1], upper[1])
    ax.set_zlim(lower[2], upper[2])
    ax.set_box_aspect(upper - lower)
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=6)


def _extent(*arrays):
    finite = np.concatenate([a[np.isfinite(a).all(-1)] for a in arrays])
    lower, upper = finite.min(0), finite.max(0)
    pad = 0.05 * (upper - lower).max() + 1e-3
    return lower - pad, upper + pad


VIEWS = (("side", 0, 2, "x (m)", "z (m)"), ("top", 0, 1, "x (m)", "y (m)"))


def _box_outlines(episode, t: int) -> list[np.ndarray]:
    """World corners (8, 3) of every wall and gripper box of `episode` at frame `t`."""
    solids = SceneConstraints(episode.container_walls, episode.gripper_shapes, 0.0)
    boxes = solids.solids(episode.container_poses[t], episode.gripper_poses[t])
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    return [c + (signs * h) @ r.T for c, r, h in zip(boxes.centres, boxes.rotations, boxes.half)]


def _draw_boxes(ax, corners: list[np.ndarray], i: int, j: int, n_walls: int) -> None:
    """Each box's outline in the (i, j) view; walls seen face-on (thinnest along the axis
    the view hides: the front and back walls in a side view) are left out, they would
    cover the inside."""
    # matplotlib and scipy only when drawing (see _plt)
    from matplotlib.patches import Polygon
    from scipy.spatial import ConvexHull
    hidden = ({0, 1, 2} - {i, j}).pop()
    for k, box in enumerate(corners):
        if k < n_walls and np.argmin(np.ptp(box, axis=0)) == hidden:
            continue
        flat = box[:, [i, j]]
        try:
            hull = flat[ConvexHull(flat).vertices]
        except Exception:  # noqa: BLE001 - a box seen edge-on is a line: draw its extent
            hull = np.array([flat.min(0), [flat.max(0)[0], flat.min(0)[1]], flat.max(0), [flat.min(0)[0], flat.max(0)[1]]])
        wall = k < n_walls
        ax.add_patch(Polygon(hull, closed=True, facecolor="0.8" if wall else "tan", edgecolor="0.4" if wall else "saddlebrown",
                             alpha=0.55 if wall else 0.7, lw=0.8, zorder=0))


def _view_limits(true, pred, corners, i, j):
    """Axis limits of a view: the truth, and the boxes and the prediction as far as they
    lie within the truth's extent again on each side (a leak shows; a 1 m floor or an
    exploded particle does not shrink the scene to a dot)."""
    lo, hi = true[..., [i, j]].reshape(-1, 2).min(0), true[..., [i, j]].reshape(-1, 2).max(0)
    span = np.maximum(hi - lo, 0.05)
    reach_lo, reach_hi = lo - span, hi + span
    extra = [pred[..., [i, j]].reshape(-1, 2)] + ([np.concatenate(corners)[:, [i, j]]] if corners else [])
    for pts in extra:
        pts = np.clip(pts[np.isfinite(pts).all(1)], reach_lo, reach_hi)
        if len(pts):
            lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
    pad = 0.04 * (hi - lo).max() + 1e-3
    return lo - pad, hi + pad


def snapshots(path: Path, true: np.ndarray, pred: np.ndarray, material: np.ndarray, frames=None,
              title: str = "", episode=None) -> Path:
    """Truth and prediction at three frames, side (x-z) and top (x-y) views at equal
    scale: the truth coloured by material, the prediction by each particle's position
    error, the container walls (grey) and grippers (brown) drawn where they are at that
    frame when `episode` is given."""
    plt = _plt()
    frames = frames or [len(true) // 3, 2 * len(true) // 3, len(true) - 1]
    error = np.linalg.norm(np.nan_to_num(pred[frames], nan=1e3) - true[frames], axis=-1)
    vmax = max(float(np.percentile(error, 99)), 1e-6)
    n_walls = len(episode.container_walls) if episode is not None else 0
    outlines = {t: _box_outlines(episode, t) if episode is not None else [] for t in frames}
    fig, axes = plt.subplots(4, len(frames), figsize=(4.2 * len(frames) + 1.0, 12.5), squeeze=False)
    fig.subplots_adjust(left=0.06, right=0.88, top=0.92, bottom=0.04, hspace=0.35, wspace=0.3)
    for col, t in enumerate(frames):
        for v, (view, i, j, xl, yl) in enumerate(VIEWS):
            lo, hi = _view_limits(true[frames], pred[frames], sum(outlines.values(), []), i, j)
            for row, (data, name) in enumerate(((true[t], "truth"), (pred[t], "predicted"))):
                ax = axes[2 * v + row, col]
                _draw_boxes(ax, outlines[t], i, j, n_walls)
                if name == "truth":
                    art = ax.scatter(data[:, i], data[:, j], c=material, cmap="tab10", vmin=0, vmax=9, s=3)
                else:
                    art = ax.scatter(data[:, i], data[:, j], c=error[col], cmap="viridis", vmin=0, vmax=vmax, s=3)
                ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), xlabel=xl, ylabel=yl, aspect="equal")
                ax.set_title(f"{name}, {view} view, frame {t}", fontsize=9)
                ax.tick_params(labelsize=7)
    fig.colorbar(art, cax=fig.add_axes([0.91, 0.3, 0.015, 0.4]), label="prediction: position error (m)")
    fig.suptitle(title + "\ntruth coloured by material, prediction by error; grey: walls, brown: grippers",
                 fontsize=10)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def animation(path: Path, true: np.ndarray, pred: np.ndarray, material: np.ndarray, every: int = 3,
              title: str = "") -> Path:
    """GIF of truth and prediction side by side."""
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter   # see _plt
    lower, upper = _extent(true, pred)
    fig = plt.figure(figsize=(7, 3.6))
    axes = [fig.add_subplot(1, 2, i + 1, projection="3d") for i in range(2)]
    frames = list(range(0, len(true), every))

    def draw(t):
        for ax, data, name in zip(axes, (true, pred), ("truth", "predicted")):
            ax.cla()
            _scatter(ax, data[t], material, lower, upper, f"{name}, frame {t}")
        fig.suptitle(title, fontsize=9)

    FuncAnimation(fig, draw, frames=frames).save(path, writer=PillowWriter(fps=max(1, 20 // every)))
    plt.close(fig)
    return path


def _mark_failure(ax, curve: np.ndarray, failure: int, colour: str, fallback: float) -> None:
    t = min(failure, len(curve) - 1)
    ax.plot([t], [max(curve[t] if math.isfinite(curve[t]) else fallback, 1e-12)], "x", color=colour, markersize=10,
            mew=2)


def error_vs_step(path: Path, title: str, series: list[dict], long_title: str | None = None,
                  training_frames: int = 0) -> Path:
    """Position M3SE per rollout step (log), one colour per model, an x where a rollout
    failed. series: {label, runs: [(per-step M3SE from frame 0, failure step or None)],
    long: one such pair or None}. Left panel: every model's runs; with `long_title` a
    right panel of the long rollouts, the training episodes' length dashed."""
    plt = _plt()
    panels = 2 if long_title is not None else 1
    fig, axes = plt.subplots(1, panels, figsize=(6.2 * panels, 4.2), squeeze=False)
    for k, s in enumerate(series):
        colour = f"C{k % 10}"
        for j, (curve, failure) in enumerate(s["runs"]):
            curve = np.asarray(curve, dtype=np.float64)
            axes[0, 0].plot(np.arange(1, len(curve)), np.maximum(curve[1:], 1e-12), color=colour, alpha=0.75, lw=1.2,
                            label=s["label"] if j == 0 else None)
            if failure is not None:
                _mark_failure(axes[0, 0], curve, failure, colour, 1.0)
        if s.get("long") is not None:
            curve, failure = np.asarray(s["long"][0], dtype=np.float64), s["long"][1]
            axes[0, 1].plot(np.arange(1, len(curve)), np.maximum(curve[1:], 1e-12), color=colour, lw=1.2,
                            label=s["label"])
            if failure is not None:
                finite = np.isfinite(curve)
                _mark_failure(axes[0, 1], curve, failure, colour, curve[finite].max() if finite.any() else 1.0)
    axes[0, 0].set_title(title, fontsize=10)
    if long_title is not None:
        axes[0, 1].set_title(long_title, fontsize=10)
        axes[0, 1].axvline(training_frames - 1, color="grey", ls="--", lw=1)
        axes[0, 1].text(training_frames - 1, 1, " training length", fontsize=7, color="grey",
                        transform=axes[0, 1].get_xaxis_transform(), va="top")
    for ax in axes[0]:
        ax.set_yscale("log")
        ax.set_xlabel("rollout step")
        ax.set_ylabel("position M3SE (m²)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


SIZE_MARKERS = {"tiny": "v", "small": "o", "default": "s", "": "s", "shipped": "*"}
OTHER_MARKERS = ("D", "^", "P", "X", "h")   # sizes not named above, in order of appearance


FAMILY_ORDER = ("TIE+", "TIE", "Implicit edges", "Transformer", "GNS")   # colours C0.. in every chart


def chart_styles(rows: list[dict]) -> dict:
    """(family, size, params) -> (colour index, marker): one colour per model family, the
    same in every chart (FAMILY_ORDER, then others in order of appearance), one marker
    per size. Budgets are told by fill (styled in speed_vs_accuracy)."""
    families = list(FAMILY_ORDER) + [f for f in dict.fromkeys(r["family"] for r in rows) if f not in FAMILY_ORDER]
    others = [z for z in dict.fromkeys(r.get("size", "default") for r in rows) if z not in SIZE_MARKERS]
    styles = {}
    for r in rows:
        size = r.get("size", "default")
        marker = SIZE_MARKERS.get(size) or OTHER_MARKERS[others.index(size) % len(OTHER_MARKERS)]
        styles[(r["family"], size, r["params"])] = (families.index(r["family"]), marker)
    return styles


def _error_bars(ax, r: dict, colour) -> None:
    """The min-max over seeds around a point, where the row has them."""
    x, y = r["ms_per_step"], r["m3se"]
    xr, yr = r.get("ms_range"), r.get("m3se_range")
    if xr is None or yr is None or not np.isfinite([*xr, *yr]).all():
        return
    ax.errorbar([x], [y], xerr=[[x - xr[0]], [xr[1] - x]], yerr=[[y - yr[0]], [yr[1] - y]], fmt="none",
                ecolor=colour, elinewidth=1, capsize=3, alpha=0.8, zorder=2)


def speed_vs_accuracy(path: Path, rows: list[dict], title: str) -> Path:
    """rows: {family, params, ms_per_step, m3se} and, where known, size, seeds, budget (its
    label), budget_minutes, ms_range and m3se_range ((min, max) over seeds). Log-log; one
    colour per model family, one marker per size (chart_styles), the largest budget filled
    and smaller ones hollow, a line joining a model's budgets, error bars for the min-max
    over seeds; each model labelled once with its family, size and parameter count."""
    plt = _plt()
    # matplotlib only when drawing (see _plt)
    from matplotlib.lines import Line2D
    from matplotlib.ticker import NullFormatter
    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    key = lambda r: (r["family"], r.get("size", "default"), r["params"])  # noqa: E731
    styles = chart_styles(rows)
    palette = plt.get_cmap("tab10")
    order = lambda r: r.get("budget_minutes") or 0  # noqa: E731
    budgets = list(dict.fromkeys(r.get("budget", "") for r in sorted(rows, key=order)))
    for model, (colour_index, marker) in styles.items():
        colour = palette(colour_index % 10)
        mine = sorted((r for r in rows if key(r) == model), key=order)
        if len(mine) > 1:
            ax.plot([r["ms_per_step"] for r in mine], [r["m3se"] for r in mine], "-", color=colour, lw=1, alpha=0.7)
        for r in mine:   # the largest budget filled, smaller ones (the 10-minute point) hollow
            _error_bars(ax, r, colour)
            full = r.get("budget", "") == budgets[-1]
            ax.scatter(r["ms_per_step"], r["m3se"], s=70 if marker == "*" else 55, marker=marker, zorder=3,
                       facecolor=colour if full else "white", edgecolor=colour if not full else "k", linewidth=1.2)
        family, size, params = model
        name = family if size in ("default", "") else f"{family} {size}"
        size_text = f"{params / 1e6:.2f}M" if params >= 1e5 else f"{params / 1e3:.1f}k"
        ax.annotate(f"{name} ({size_text})", (mine[-1]["ms_per_step"], mine[-1]["m3se"]), fontsize=7,
                    color=colour, textcoords="offset points", xytext=(5, 3))
    handles = [Line2D([], [], color=palette(i % 10), marker="o", ls="", label=f)
               for f, i in dict.fromkeys((k[0], v[0]) for k, v in styles.items())]
    handles += [Line2D([], [], color="0.3", marker=m, ls="", label=z or "default")
                for z, m in dict.fromkeys((k[1], v[1]) for k, v in styles.items())]
    if len(budgets) > 1:
        handles += [Line2D([], [], color="0.3", marker="o", ls="", markerfacecolor="white" if b != budgets[-1] else "0.3",
                           label=b or "no budget") for b in budgets]
    ax.legend(handles=handles, fontsize=7, loc="best")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("inference ms/step (this CPU)")
    ax.set_ylabel("rollout position M3SE (m²)")
    seeds = max((r.get("seeds", 1) for r in rows), default=1)
    legend = "colour: model family; marker: size" + ("; hollow: smaller budget" if len(budgets) > 1 else "")
    if seeds > 1:
        legend += f"\nbars: min–max over seeds (up to {seeds}), points: seed means"
    ax.set_title(f"{title}\n{legend}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def cost_vs_interactions(path: Path, rows: list[dict]) -> Path:
    """rows: {model, measure, interactions, ms}; one panel per measure."""
    plt = _plt()
    measures = list(dict.fromkeys(r["measure"] for r in rows))
    fig, axes = plt.subplots(1, len(measures), figsize=(4.5 * len(measures), 4), squeeze=False)
    for ax, measure in zip(axes[0], measures):
        for k, model in enumerate(dict.fromkeys(r["model"] for r in rows)):
            pts = sorted((r["interactions"], r["ms"]) for r in rows if r["model"] == model and r["measure"] == measure
                         and r["ms"] is not None)
            if pts:
                ax.plot(*zip(*pts), "o-", color=f"C{k}", label=model)
            failed = [r["interactions"] for r in rows if r["model"] == model and r["measure"] == measure
                      and r["ms"] is None]
            for x in failed:
                ax.axvline(x, color=f"C{k}", linestyle=":", alpha=0.6)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("interactions (edges)")
        ax.set_ylabel("ms")
        ax.set_title(measure, fontsize=10)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def tracking_snapshots(path: Path, true: np.ndarray, untracked: np.ndarray, tracked: np.ndarray,
                       material: np.ndarray, episode, hidden_above_y: float | None, frames=None,
                       title: str = "") -> Path:
    """Truth, the untracked and the tracked rollout at three frames: side view (x-z) of
    each, and a top view (x-y) of the tracked one with the hidden half shaded; the
    rollouts coloured by each particle's position error on one scale."""
    plt = _plt()
    frames = frames or [len(true) // 3, 2 * len(true) // 3, len(true) - 1]
    errors = {name: np.linalg.norm(np.nan_to_num(p[frames], nan=1e3) - true[frames], axis=-1)
              for name, p in (("untracked", untracked), ("tracked", tracked))}
    vmax = max(float(np.percentile(errors["untracked"], 99)), 1e-6)
    n_walls = len(episode.container_walls)
    rows = (("truth", true, 0, 2), ("no tracking", untracked, 0, 2), ("tracking", tracked, 0, 2),
            ("tracking, top", tracked, 0, 1))
    fig, axes = plt.subplots(len(rows), len(frames), figsize=(4.2 * len(frames) + 1.0, 3.1 * len(rows)), squeeze=False)
    fig.subplots_adjust(left=0.06, right=0.88, top=0.9, bottom=0.05, hspace=0.4, wspace=0.3)
    for col, t in enumerate(frames):
        outline = _box_outlines(episode, t)
        for row, (name, data, i, j) in enumerate(rows):
            ax = axes[row, col]
            lo, hi = _view_limits(true[frames], np.concatenate([untracked[frames], tracked[frames]]), outline, i, j)
            _draw_boxes(ax, outline, i, j, n_walls)
            if row == 0:
                art = ax.scatter(data[t][:, i], data[t][:, j], c=material, cmap="tab10", vmin=0, vmax=9, s=3)
            else:
                error = errors["untracked" if row == 1 else "tracked"][col]
                art = ax.scatter(data[t][:, i], data[t][:, j], c=error, cmap="viridis", vmin=0, vmax=vmax, s=3)
                colour_bar = art
            if j == 1 and hidden_above_y is not None:
                ax.axhspan(hidden_above_y, hi[1], color="k", alpha=0.12, zorder=0)
                ax.text(lo[0], hi[1], " hidden from the camera", fontsize=7, va="top")
            ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), xlabel="x (m)", ylabel="yz"[j - 1] + " (m)",
                   aspect="equal")
            ax.set_title(f"{name}, frame {t}", fontsize=9)
            ax.tick_params(labelsize=7)
    fig.colorbar(colour_bar, cax=fig.add_axes([0.91, 0.3, 0.015, 0.4]), label="position error (m)")
    fig.suptitle(title + "\ntruth coloured by material, rollouts by error; grey: walls", fontsize=10)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def fluid_front(path: Path, rows: list[dict]) -> Path:
    """The fluid's front and mean height over time, prediction against truth (BoxBath's dam break)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    colours: dict[str, str] = {}
    for r in (r for r in rows if "fluid_front_pred" in r):
        first = r["model"] not in colours
        colour = colours.setdefault(r["model"], f"C{len(colours) % 10}")
        for ax, key in zip(axes, ("fluid_front", "fluid_height")):
            ax.plot(r[f"{key}_pred"], color=colour, alpha=0.7, label=r["model"] if first else None)
            ax.plot(r[f"{key}_true"], color="k", alpha=0.3, lw=1, label="truth" if first and not ax.lines[:-1]
                    else None)
    axes[0].set_ylabel("fluid front: largest distance from the -x inner wall (m)")
    axes[1].set_ylabel("fluid mean height above the floor (m)")
    for ax in axes:
        ax.set_xlabel("frame")
        ax.legend(fontsize=8)
    fig.suptitle("Fluid front and height: prediction (colour) vs truth (grey), one line per episode")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
