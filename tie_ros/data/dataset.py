"""The training dataset written by ``bag2data`` and read by the trainer/evaluator.

Layout of a dataset folder::

    dataset.json            index + metadata (below)
    episodes/<name>.npz     one compressed NPZ per episode

Why this format: NPZ is numpy-native (no extra dependency, loads without pickle),
holds each episode's own particle count and gripper count, compresses well
(zip/deflate), and one file per episode keeps splits cheap (a split is a list of
names) and loading lazy (an episode is opened only when asked for).

Each NPZ holds the Episode's arrays with their exact dtypes — ``positions``
(T,N,3) float32, ``velocities`` (T,N,3) float32, ``particle_material`` (N,)
int32, ``container_poses`` (T,7) float64, ``gripper_poses`` (T,G,7) float64 — and
``info``, a 0-d string array with ``info_to_json(episode.info())`` (domain, dt,
materials, walls, gripper shapes, spacing, start_time, meta), so every file is
self-contained and :meth:`Dataset.episode` rebuilds the Episode exactly.

``dataset.json`` keys::

    format           "tie_ros.dataset"
    format_version   FORMAT_VERSION (readers refuse other versions)
    created_by       tool and package version
    domains          sorted list of the episodes' domains
    materials        [{"name", "kind"}, ...] shared by every episode
    dt               seconds per frame, shared by every episode
    spacing          particle spacing (m) when all episodes agree, else their median
    spacing_varies   true when the episodes' spacings differ (see each episode's entry)
    topics           the bag topic names used
    seed, split_fractions   how the split was drawn
    splits           {"train": [names], "valid": [...], "test": [...]}
    episodes         {name: {file, domain, frames, particles, grippers, spacing,
                             source, source_sha256, split, report}}
    stats            normalisation statistics over the train split, flat, each a
                     list of 3 floats (per axis x, y, z): position_mean, position_std,
                     velocity_mean, velocity_std, acceleration_mean, acceleration_std;
                     acceleration = (v[t+1] - v[t]) / dt; std is the population std
                     floored at STD_FLOOR so dividing by it is always safe
    stats_info       {"split": "train", "episodes": n, "samples": {position|velocity|
                     acceleration: count}}
    radius           interaction radius from the episodes' meta["radius"] when they
                     agree, else null
"""
from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tie_ros.core.episode import Episode, Material, info_to_json, materials_from_info, shapes_from_info

FORMAT = "tie_ros.dataset"
FORMAT_VERSION = 1
SPLITS = ("train", "valid", "test")
STD_FLOOR = 1e-8
ARRAYS = {"positions": np.float32, "velocities": np.float32, "particle_material": np.int32,
          "container_poses": np.float64, "gripper_poses": np.float64}


class DatasetError(ValueError):
    """A dataset that cannot be read; the message is one line."""


# ----------------------------------------------------------------- episode files

def save_episode(episode: Episode, path: str | Path) -> None:
    """Write one episode NPZ (deflate level 1: ~3x faster than savez_compressed's
    default level at a size within a few per cent for float data; np.load reads it)."""
    arrays = {k: np.ascontiguousarray(getattr(episode, k), dtype=dt) for k, dt in ARRAYS.items()}
    arrays["info"] = np.array(info_to_json(episode.info()))
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, value in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, value, allow_pickle=False)


def load_episode(path: str | Path) -> Episode:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ARRAYS}
            info = json.loads(str(z["info"][()]))
    except FileNotFoundError:
        raise DatasetError(f"{path}: episode file is missing; re-run bag2data") from None
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as err:
        raise DatasetError(f"{path}: episode file is corrupt ({type(err).__name__}: {err}); re-run bag2data") from None
    try:
        episode = Episode(
            domain=info["domain"], dt=float(info["dt"]), materials=materials_from_info(info["materials"]),
            container_walls=shapes_from_info(info["container_walls"]),
            gripper_shapes=shapes_from_info(info["gripper_shapes"]), spacing=float(info["spacing"]),
            start_time=float(info["start_time"]), meta=info.get("meta") or {}, **arrays)
        episode.validate()
    except (KeyError, TypeError, ValueError) as err:
        raise DatasetError(f"{path}: episode file is inconsistent ({type(err).__name__}: {err}); "
                           f"re-run bag2data") from None
    return episode


# ----------------------------------------------------------------- statistics

class RunningStats:
    """Per-axis mean/std of (..., 3) samples, accumulated in float64."""

    def __init__(self):
        self.n = 0
        self.shift = None  # first batch's mean: keeps the sum of squares well conditioned
        self.total = np.zeros(3)
        self.total_sq = np.zeros(3)

    def add(self, values: np.ndarray) -> None:
        v = np.asarray(values, dtype=np.float64).reshape(-1, 3)
        if not len(v):
            return
        if self.shift is None:
            self.shift = v.mean(axis=0)
        v = v - self.shift
        self.n += len(v)
        self.total += v.sum(axis=0)
        self.total_sq += np.square(v).sum(axis=0)

    def result(self) -> tuple[list[float], list[float]]:
        if self.n == 0:
            return [0.0] * 3, [1.0] * 3
        mean = self.total / self.n
        var = np.maximum(self.total_sq / self.n - mean ** 2, 0.0)
        mean = mean + self.shift
        return mean.tolist(), np.maximum(np.sqrt(var), STD_FLOOR).tolist()


class EpisodeStats:
    """Normalisation statistics over a set of episodes (position, velocity, acceleration)."""

    def __init__(self):
        self.position, self.velocity, self.acceleration = RunningStats(), RunningStats(), RunningStats()

    def add(self, episode: Episode) -> None:
        self.position.add(episode.positions)
        self.velocity.add(episode.velocities)
        if episode.num_frames > 1:
            self.acceleration.add(np.diff(episode.velocities.astype(np.float64), axis=0) / episode.dt)

    def result(self) -> dict:
        """Flat stats: {position|velocity|acceleration}_{mean|std} -> [x, y, z]."""
        out = {}
        for name in ("position", "velocity", "acceleration"):
            out[f"{name}_mean"], out[f"{name}_std"] = getattr(self, name).result()
        return out

    def counts(self) -> dict:
        return {name: int(getattr(self, name).n) for name in ("position", "velocity", "acceleration")}


def assign_splits(names: list[str], fractions=(0.8, 0.1, 0.1), seed: int = 0) -> dict[str, str]:
    """Episode name -> split.  Depends only on the set of names, the fractions and the
    seed (names are sorted before the seeded shuffle).  Counts are the fractions of
    len(names) rounded by largest remainder (ties favour train, then valid); with a
    positive train fraction a non-empty dataset gets at least one train episode, with a
    zero one none (a dataset only to evaluate on)."""
    frac = np.asarray(fractions, dtype=np.float64)
    if frac.shape != (3,) or (frac < 0).any() or frac.sum() <= 0:
        raise ValueError(f"split fractions must be 3 non-negative numbers with a positive sum, got {list(fractions)}")
    frac = frac / frac.sum()
    n = len(names)
    counts = np.floor(frac * n).astype(int)
    rest = frac * n - counts
    for i in sorted(range(3), key=lambda j: (-rest[j], j))[: n - counts.sum()]:
        counts[i] += 1
    if n and counts[0] == 0 and frac[0] > 0:
        counts[int(np.argmax(counts))] -= 1
        counts[0] += 1
    order = np.random.default_rng(seed).permutation(n)
    ordered = sorted(names)
    out, start = {}, 0
    for split, c in zip(SPLITS, counts):
        for i in order[start:start + c]:
            out[ordered[i]] = split
        start += c
    return out


# ----------------------------------------------------------------- reading

@dataclass
class Dataset:
    path: Path
    meta: dict

    @property
    def names(self) -> list[str]:
        return list(self.meta["episodes"])

    @property
    def stats(self) -> dict:
        return self.meta["stats"]

    @property
    def info(self) -> dict:
        """Dataset-level scene facts: domain, domains, dt, spacing, radius, materials."""
        domains = list(self.meta.get("domains") or [])
        return {"domain": "+".join(domains), "domains": domains, "dt": self.dt,
                "spacing": self.meta.get("spacing"), "radius": self.meta.get("radius"),
                "materials": list(self.meta["materials"])}

    @property
    def materials(self) -> list[Material]:
        return materials_from_info(self.meta["materials"])

    @property
    def dt(self) -> float:
        return float(self.meta["dt"])

    def split(self, name: str) -> list[str]:
        if name not in self.meta["splits"]:
            raise DatasetError(f"{self.path}: no split {name!r}; splits: {', '.join(self.meta['splits'])}")
        return list(self.meta["splits"][name])

    def entry(self, name: str) -> dict:
        try:
            return self.meta["episodes"][name]
        except KeyError:
            raise DatasetError(f"{self.path}: no episode {name!r} ({len(self.names)} episodes)") from None

    def episode(self, name: str) -> Episode:
        """Load one episode (from its NPZ, on demand)."""
        return load_episode(self.path / self.entry(name)["file"])

    def __len__(self) -> int:
        return len(self.meta["episodes"])


def load_dataset(path: str | Path) -> Dataset:
    path = Path(path)
    index = path / "dataset.json"
    if not path.is_dir():
        raise DatasetError(f"{path}: no such dataset folder; create one with bag2data")
    if not index.is_file():
        raise DatasetError(f"{path}: not a dataset (no dataset.json); create one with bag2data")
    try:
        meta = json.loads(index.read_text())
    except (OSError, ValueError) as err:
        raise DatasetError(f"{index}: corrupt dataset index ({err}); re-run bag2data") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DatasetError(f"{index}: not a tie_ros dataset index; re-run bag2data")
    if meta.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{index}: dataset format version {meta.get('format_version')!r}, this tie_ros reads "
                           f"version {FORMAT_VERSION}; re-run bag2data to convert the bags again")
    for key in ("episodes", "splits", "stats", "materials", "dt"):
        if key not in meta:
            raise DatasetError(f"{index}: dataset index lacks {key!r}; re-run bag2data")
    missing = [n for n, e in meta["episodes"].items() if not (path / e.get("file", "")).is_file()]
    if missing:
        raise DatasetError(f"{path}: {len(missing)} episode file(s) missing (first: {missing[0]}); re-run bag2data")
    return Dataset(path=path, meta=meta)
