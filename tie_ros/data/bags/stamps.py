"""Time in a bag: messages ordered and de-duplicated by header stamp, poses matched to
the ground-truth frames within dt/2, the frame period, and the longest contiguous run
of frames an Episode (one uniform time grid) can hold."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tie_ros.data.bags.messages import BagError, stamp_ns
from tie_ros.data.bags.options import ReadOptions, ReadReport


def stamped(items, what: str, report: ReadReport) -> list:
    """Decoded (log ns, message) items -> (header stamp ns, message); the log times when
    a publisher left every header stamp equal (noted in the report)."""
    out = [(stamp_ns(m.header.stamp), m) for _, m in items]
    if len(out) > 1 and len({s for s, _ in out}) == 1 and len({ln for ln, _ in items}) > 1:
        report.notes.append(f"{what} header stamps are all equal: used log times")
        out = list(items)
    return out


def sorted_unique(items, topic: str, report: ReadReport) -> list:
    """items: list of (stamp_ns, payload) in bag order -> sorted, de-duplicated."""
    stamps = np.array([s for s, _ in items], dtype=np.int64)
    if len(stamps) > 1:
        late = int(np.sum(stamps[1:] < np.maximum.accumulate(stamps)[:-1]))
        if late:
            report.out_of_order[topic] = late
    order = np.argsort(stamps, kind="stable")  # stable: the first in bag order comes first
    out, seen = [], set()
    for i in order:
        s = int(stamps[i])
        if s in seen:
            report.duplicates[topic] = report.duplicates.get(topic, 0) + 1
            continue
        seen.add(s)
        out.append(items[i])
    return out


def match(frame_ns: np.ndarray, items, tol_ns: float) -> list:
    """For each frame stamp the payload of the nearest item within tol (or None)."""
    if not items:
        return [None] * len(frame_ns)
    st = np.array([s for s, _ in items], dtype=np.int64)
    idx = np.clip(np.searchsorted(st, frame_ns), 0, len(st) - 1)
    prev = np.clip(idx - 1, 0, len(st) - 1)
    best = np.where(np.abs(st[prev] - frame_ns) < np.abs(st[idx] - frame_ns), prev, idx)
    return [items[b][1] if abs(int(st[b]) - int(f)) <= tol_ns else None for b, f in zip(best, frame_ns)]


def frame_period(path: Path, scene, options: ReadOptions, frame_ns: np.ndarray, report: ReadReport) -> float:
    """dt in seconds: the scene's, else the read options', else the median stamp spacing."""
    if scene is not None and scene.dt:
        dt = float(scene.dt)
    elif options.dt:
        dt = float(options.dt)
    elif len(frame_ns) > 1:
        dt = float(np.median(np.diff(frame_ns))) / 1e9
        report.notes.append(f"dt {dt:.6g} s inferred from stamps")
    else:
        dt = 1.0
        report.notes.append("one frame only: dt set to 1 s")
    if not dt > 0:
        raise BagError(f"{path}: dt must be positive, got {dt}")
    return dt


def contiguous_run(path: Path, frame_ns: np.ndarray, dt_ns: float, keep: np.ndarray, gt_topic: str,
                   used: list[str], report: ReadReport) -> np.ndarray:
    """Indices of the longest run of consecutive frames on the dt grid among those kept
    (the earliest such run on a tie); two stamps within one period count as a duplicate
    (the first stays), and every gap goes to the report."""
    k = np.round((frame_ns - frame_ns[0]) / dt_ns).astype(np.int64)
    same = np.zeros(len(k), dtype=bool)
    same[1:] = k[1:] == k[:-1]
    if same.any():  # two stamps within one frame period: keep the first
        report.duplicates[gt_topic] = report.duplicates.get(gt_topic, 0) + int(same.sum())
        keep = keep & ~same
    for i in range(1, len(k)):
        if k[i] - k[i - 1] > 1:
            report.gaps.append((frame_ns[i - 1] / 1e9, frame_ns[i] / 1e9, int(k[i] - k[i - 1] - 1)))
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        raise BagError(f"{path}: no frame of {gt_topic} has matching input poses within dt/2; "
                       f"check the stamps of {', '.join(used)}")
    runs, start = [], 0
    for j in range(1, len(idx) + 1):
        if j == len(idx) or k[idx[j]] != k[idx[j - 1]] + 1:
            runs.append(idx[start:j])
            start = j
    run = max(runs, key=len)  # max keeps the first of equal-length runs
    report.dropped_frames = int(len(frame_ns) - int(same.sum()) - len(run))
    return run
