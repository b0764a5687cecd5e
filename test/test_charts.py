"""Charts come out as real, non-trivial image files from a small run."""
import numpy as np
from PIL import Image

from conftest import assert_picture
from tie_ros.tools import charts


def _rollout(frames=12, n=60):
    rng = np.random.default_rng(0)
    true = np.cumsum(rng.normal(0, 0.01, size=(frames, n, 3)), axis=0)
    return true, true + rng.normal(0, 0.005, size=true.shape), (np.arange(n) % 2)


def test_snapshots_and_animation(tmp_path):
    true, pred, material = _rollout()
    assert_picture(charts.snapshots(tmp_path / "snap.png", true, pred, material, title="t"))
    gif = charts.animation(tmp_path / "a.gif", true, pred, material, every=4)
    assert Image.open(gif).n_frames == 3


def test_speed_accuracy_and_cost_charts(tmp_path):
    rows = [{"family": f, "params": p, "ms_per_step": ms, "m3se": e}
            for f, p, ms, e in [("TIE+", 7.7e5, 20, 1e-3), ("TIE+", 2e5, 9, 2e-3), ("GNS", 7.7e5, 90, 2e-3)]]
    assert_picture(charts.speed_vs_accuracy(tmp_path / "sa.png", rows, "FluidShake"))
    budgets = [{"family": "TIE+", "size": "small", "params": 2e5, "ms_per_step": 9, "m3se": e, "budget": b,
                "budget_minutes": m} for b, m, e in (("10 CPU-min", 10, 3e-3), ("30 CPU-min", 30, 2e-3))]
    assert_picture(charts.speed_vs_accuracy(tmp_path / "budgets.png", budgets + rows[2:], "FluidShake"))
    cost = [{"model": m, "measure": "inference", "interactions": x, "ms": None if (m == "dense" and x > 1e5) else x / 1e3}
            for m in ("TIE+", "dense") for x in (1e4, 1e5, 1e6)]
    assert_picture(charts.cost_vs_interactions(tmp_path / "cost.png", cost))


def test_one_colour_per_family_and_one_marker_per_size():
    rows = [{"family": f, "size": z, "params": p} for f, z, p in
            [("GNS", "small", 1.8e5), ("TIE+", "tiny", 4e4), ("TIE+", "small", 1.6e5), ("TIE+", "shipped", 1.6e5),
             ("Mystery", "huge", 9e6)]]
    styles = charts.chart_styles(rows)
    colour = {k: v[0] for k, v in styles.items()}
    marker = {k: v[1] for k, v in styles.items()}
    tie_tiny, tie_small, shipped = ("TIE+", "tiny", 4e4), ("TIE+", "small", 1.6e5), ("TIE+", "shipped", 1.6e5)
    gns = ("GNS", "small", 1.8e5)
    assert colour[tie_tiny] == colour[tie_small] == colour[shipped] == 0 and colour[gns] == 4   # FAMILY_ORDER
    assert colour[("Mystery", "huge", 9e6)] == 5
    assert len({marker[tie_tiny], marker[tie_small], marker[shipped]}) == 3 and marker[gns] == marker[tie_small]
