"""Pictures of rollouts and benchmark results (matplotlib, Agg backend, PNG/GIF)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MPLCONFIGDIR", str(Path(__file__).resolve().parents[1] / ".cache" / "matplotlib"))


def _plt():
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


def snapshots(path: Path, true: np.ndarray, pred: np.ndarray, material: np.ndarray, frames=None,
              title: str = "") -> Path:
    """True (top) vs predicted (bottom) particles at three frames."""
    plt = _plt()
    frames = frames or [len(true) // 3, 2 * len(true) // 3, len(true) - 1]
    lower, upper = _extent(true[frames], pred[frames])
    fig = plt.figure(figsize=(3.2 * len(frames), 6.4))
    for col, t in enumerate(frames):
        _scatter(fig.add_subplot(2, len(frames), col + 1, projection="3d"), true[t], material, lower, upper,
                 f"truth, frame {t}")
        _scatter(fig.add_subplot(2, len(frames), len(frames) + col + 1, projection="3d"), pred[t], material,
                 lower, upper, f"predicted, frame {t}")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def animation(path: Path, true: np.ndarray, pred: np.ndarray, material: np.ndarray, every: int = 3,
              title: str = "") -> Path:
    """GIF of truth and prediction side by side."""
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter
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


def speed_vs_accuracy(path: Path, rows: list[dict], title: str) -> Path:
    """rows: {model, params, ms_per_step, m3se}; log-log, one marker per model size."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    families = {}
    for r in rows:
        colour = families.setdefault(r["family"], f"C{len(families)}")
        ax.scatter(r["ms_per_step"], r["m3se"], color=colour, s=40, label=r["family"])
        ax.annotate(f"{r['params'] / 1e6:.2f}M", (r["ms_per_step"], r["m3se"]), fontsize=7,
                    textcoords="offset points", xytext=(4, 4))
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles))
    ax.legend(unique.values(), unique.keys(), fontsize=8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("inference ms/step (this CPU)")
    ax.set_ylabel("rollout position M3SE (m²)")
    ax.set_title(title, fontsize=10)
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
