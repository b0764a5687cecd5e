"""bag2data: convert recorded bags into a training dataset (see tie_ros.data.dataset for
the format: one compressed NPZ per episode + dataset.json with materials, dt,
splits and train-split normalisation statistics).

    bag2data INPUTS... -o OUT [--force] [--split 0.8 0.1 0.1] [--seed 0] [--scene FILE]
             [--gt-topic /particles_gt] [--gripper-topic /gripper_poses]
             [--container-topic /container_pose] [--clock-topic /clock]
    bag2data --scene-template > scene.yaml

INPUTS are bags (rosbag2 folders or .mcap files), folders of bags, or glob patterns.
Each bag's scene (materials and their kinds, walls, grippers, spacing, dt) comes from
--scene FILE when given, else from the bag's own scene info (/tie_ros/scene_info).  A
bag with neither is refused unless --material-kind accepts materials named
material_<k>, all of that kind, and no walls (see docs/flex.md, "your own bags").

Episodes are named after their bag (folder name or .mcap stem; a numeric suffix
makes repeated names unique) and split train/valid/test by episode with --seed.

Safety: an existing OUT is never touched without --force.  The dataset is built in
OUT.tmp-<pid> and renamed into place at the end (with --force the old dataset is
renamed away first and deleted last), so an interrupted run leaves no half
dataset.  --force refuses to replace a non-empty folder that is not a dataset.

Bad bags do not stop the run: the good ones are converted, each bad one is listed
on stderr as one line ``path: reason``, never with a traceback.  An episode whose
materials (names and kinds, in order) or dt differ from the first good episode's is
a bad bag too.

Exit codes:
    0  every input converted
    1  nothing written: usage error, OUT exists without --force, no bag converted
    2  dataset written, but some inputs were bad (listed on stderr)
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np

import tie_ros
from tie_ros.data import dataset
from tie_ros.data.bags import BagError, ReadOptions, TopicNames, find_bags, read_episode
from tie_ros.data.scene_file import TEMPLATE, SceneError, load_scene_file

EXIT_OK, EXIT_FAIL, EXIT_PARTIAL = 0, 1, 2


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors exit 1 (2 means "some bags were bad")
        self.print_usage(sys.stderr)
        raise UsageError(f"{self.prog}: error: {message}")


def build_parser() -> argparse.ArgumentParser:
    t = TopicNames()
    p = _Parser(prog="bag2data", description="Convert recorded bags (rosbag2 folders or .mcap files) into a "
                                             "tie_ros training dataset.",
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog="exit codes: 0 all converted; 1 nothing written (usage error, OUT exists, all bags bad); "
                       "2 dataset written but some inputs were bad")
    p.add_argument("inputs", nargs="*", metavar="INPUTS", help="bags, folders of bags, or glob patterns")
    p.add_argument("-o", "--output", type=Path, metavar="OUT", help="dataset folder to create")
    p.add_argument("--scene", type=Path, metavar="FILE",
                   help="scene description (YAML) of every input bag: material names, kinds and points, walls, "
                        "grippers and their pose topics, spacing, dt, up axis, scale; replaces the bags' own scene "
                        "info (--scene-template prints every key)")
    p.add_argument("--scene-template", action="store_true",
                   help="print a commented scene file (the schema of --scene and of /tie_ros/scene_info) and exit")
    p.add_argument("--force", action="store_true", help="replace an existing dataset at OUT")
    p.add_argument("--split", nargs=3, type=float, default=[0.8, 0.1, 0.1], metavar=("TRAIN", "VALID", "TEST"),
                   help="split fractions by episode (default 0.8 0.1 0.1): counts are the fractions of the "
                        "episode count rounded by largest remainder, the episodes drawn by --seed from their "
                        "sorted names; a positive train fraction always gets at least one episode, a zero "
                        "fraction none (e.g. 0 0 1: everything to evaluate on)")
    p.add_argument("--split-by-folder", action="store_true",
                   help="keep the splits the bags' folders give: a bag in (or one level below) a folder named "
                        "train/, valid/ or test/ goes to that split; --split is then ignored and "
                        "a bag under none of them is an error")
    p.add_argument("--seed", type=int, default=0, help="seed of the split shuffle (default 0)")
    p.add_argument("--gt-topic", default=t.gt, help=f"ground-truth PointCloud2 topic (default {t.gt})")
    p.add_argument("--gripper-topic", default=t.grippers, help=f"gripper PoseArray topic (default {t.grippers})")
    p.add_argument("--container-topic", default=t.container,
                   help=f"container PoseStamped topic (default {t.container})")
    p.add_argument("--clock-topic", default=t.clock, help=f"clock topic (default {t.clock}; not needed to read)")
    p.add_argument("--scene-info-topic", default=t.scene_info, help=f"scene info topic (default {t.scene_info})")
    foreign = p.add_argument_group("bags without scene info and no --scene (better: write a scene file)")
    foreign.add_argument("--material-kind", default=None, choices=["fluid", "plastic", "rigid"],
                         help="accept such bags: materials material_<k> from the cloud's labels, all of this kind, "
                              "no walls, zero-size grippers (without it such a bag is refused)")
    foreign.add_argument("--domain", default="unknown", help="domain name (default unknown)")
    foreign.add_argument("--spacing", type=float, default=None,
                         help="particle spacing in m (default: estimated from the first frame)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def sha256_of_bag(bag: Path) -> str:
    """sha256 of the bag's .mcap (of the .mcap files concatenated in name order for a
    multi-file rosbag2 folder)."""
    files = [bag] if bag.is_file() else sorted(bag.glob("*.mcap"))
    digest = hashlib.sha256()
    for f in files:
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()


def episode_name(bag: Path, taken: set[str]) -> str:
    base = re.sub(r"[^A-Za-z0-9_.-]+", "_", bag.stem if bag.is_file() else bag.name).strip("._") or "episode"
    name, k = base, 2
    while name in taken:
        name, k = f"{base}_{k}", k + 1
    taken.add(name)
    return name


def split_folder(bag: Path) -> str | None:
    """The split named by the bag's folder or the one above it (train, valid or test);
    not higher, so a checkout that happens to sit under a folder named test is no split."""
    for parent in Path(bag).resolve().parents[:2]:
        if parent.name in ("train", "valid", "test"):
            return parent.name
    return None


def _line(bag, err) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if text.startswith(str(bag)) else f"{bag}: {text}"


def _materials(episode) -> list[dict]:
    return [{"name": m.name, "kind": m.kind} for m in episode.materials]


def _common(values):
    values = [v for v in values if v is not None]
    return values[0] if values and all(v == values[0] for v in values) else None


class _Converter:
    """Saves bags one by one as episodes under `work`, each checked against what the
    first good bag fixed for the whole dataset (materials and dt)."""

    def __init__(self, args, work: Path, topics):
        self.args, self.work, self.topics = args, work, topics
        self.options = ReadOptions(domain=args.domain, material_kind=args.material_kind or "fluid",
                                   spacing=args.spacing, scene=args.scene_parsed)
        self.entries: dict[str, dict] = {}
        self.materials = self.dt = None
        self.taken: set[str] = set()
        self.frames_total, self.seconds = 0, 0.0

    def add_all(self, bags: list, bad: list[str]) -> None:
        """Convert every bag; a bad one becomes a line in `bad`, never a traceback."""
        from tqdm import tqdm   # tqdm only while converting: bag2data --help stays fast
        bar = tqdm(bags, desc="bag2data", unit="bag", file=sys.stderr, disable=self.args.no_progress or not bags,
                   dynamic_ncols=True)
        for bag in bar:
            started = time.perf_counter()
            try:
                self.add(bag)
            except KeyboardInterrupt:
                raise
            except BagError as err:
                bad.append(_line(bag, err))
            except Exception as err:  # never a traceback for a bad bag
                bad.append(_line(bag, f"{bag}: unexpected {type(err).__name__}: {err}"))
            self.seconds += time.perf_counter() - started
            bar.set_postfix(frames=self.frames_total, refresh=False)
        bar.close()

    def add(self, bag: Path) -> None:
        episode, report = read_episode(bag, topics=self.topics, options=self.options)
        self._check_scene_known(bag, report)
        self._check_matches_dataset(bag, episode)
        folder_split = self._folder_split(bag)
        name = episode_name(bag, self.taken)
        file = f"episodes/{name}.npz"
        dataset.save_episode(episode, self.work / file)
        self.entries[name] = {
            "file": file, "domain": episode.domain, "frames": episode.num_frames,
            "particles": episode.num_particles, "grippers": int(episode.gripper_poses.shape[1]),
            "spacing": episode.spacing, "radius": episode.meta.get("radius"),
            "source": str(bag), "source_sha256": sha256_of_bag(bag),
            "report": report.summary(), "clean": report.clean, "split": folder_split,
        }
        self.frames_total += episode.num_frames

    def _check_scene_known(self, bag: Path, report) -> None:
        if report.scene_info == "absent" and self.args.material_kind is None:
            raise BagError(f"{bag}: no scene info, so material names, kinds and walls are unknown; write a "
                           f"scene file (bag2data --scene-template > scene.yaml) and pass --scene scene.yaml, "
                           f"or pass --material-kind to accept material_<k> of one kind and no walls")

    def _check_matches_dataset(self, bag: Path, episode) -> None:
        """The first bag that gets this far sets the dataset's materials and dt (even if it
        fails a later check); every other one must match them."""
        if self.materials is None:
            self.materials, self.dt = _materials(episode), episode.dt
        elif _materials(episode) != self.materials:
            raise BagError(f"{bag}: materials {_materials(episode)} differ from the dataset's {self.materials} "
                           f"(set by the first bag); convert these bags into separate datasets")
        elif abs(episode.dt - self.dt) > 1e-9 * self.dt:
            raise BagError(f"{bag}: dt {episode.dt} differs from the dataset's {self.dt}; "
                           f"convert these bags into separate datasets")

    def _folder_split(self, bag: Path) -> str | None:
        if not self.args.split_by_folder:
            return None
        split = split_folder(bag)
        if split is None:
            raise BagError(f"{bag}: --split-by-folder: no train/, valid/ or test/ folder above this bag; "
                           f"move it into one or drop --split-by-folder")
        return split


def _assign_splits(args, entries: dict[str, dict]) -> dict[str, list[str]]:
    """{split: sorted episode names}, by folder or drawn with --seed; each entry's "split"
    is set to its own."""
    if args.split_by_folder:
        splits_of = {name: entry["split"] for name, entry in entries.items()}
    else:
        splits_of = dataset.assign_splits(list(entries), args.split, args.seed)
    for name, entry in entries.items():
        entry["split"] = splits_of[name]
    return {s: sorted(n for n, v in splits_of.items() if v == s) for s in ("train", "valid", "test")}


def _train_stats(work: Path, entries: dict[str, dict], train: list[str]):
    """Normalisation statistics of the train split: a second pass over the written episodes
    (the first pass keeps one episode in memory at a time)."""
    stats = dataset.EpisodeStats()
    for name in train:
        stats.add(dataset.load_episode(work / entries[name]["file"]))
    return stats


def _dataset_meta(args, conv: _Converter, splits: dict[str, list[str]], stats) -> dict:
    """The contents of dataset.json."""
    entries, topics = conv.entries, conv.topics
    spacings = [e["spacing"] for e in entries.values()]
    return {
        "format": dataset.FORMAT,
        "format_version": dataset.FORMAT_VERSION,
        "created_by": f"tie_ros {tie_ros.__version__} bag2data",
        "domains": sorted({e["domain"] for e in entries.values()}),
        "materials": conv.materials,
        "dt": conv.dt,
        "spacing": _common(spacings) if _common(spacings) is not None else float(np.median(spacings)),
        "spacing_varies": _common(spacings) is None,
        "radius": _common([e["radius"] for e in entries.values()]),
        "topics": {"gt": topics.gt, "grippers": topics.grippers, "container": topics.container,
                   "clock": topics.clock, "scene_info": topics.scene_info},
        "scene_file": str(args.scene) if args.scene else None,
        "seed": args.seed,
        "split_fractions": None if args.split_by_folder else list(args.split),
        "split_by_folder": bool(args.split_by_folder),
        "splits": splits,
        "episodes": entries,
        "stats": stats.result(),
        "stats_info": {"split": "train", "episodes": len(splits["train"]), "samples": stats.counts()},
    }


def _summary(args, conv: _Converter, splits: dict[str, list[str]], num_bad: int) -> list[str]:
    entries, frames_total, seconds = conv.entries, conv.frames_total, conv.seconds
    rate = frames_total / seconds if seconds > 0 else float("inf")
    how = "by folder" if args.split_by_folder else f"seed {args.seed}"
    summary = [f"bag2data: converted {len(entries)} of {len(entries) + num_bad} input(s): {frames_total} frames "
               f"in {seconds:.2f} s ({rate:.0f} frames/s)",
               f"bag2data: split train/valid/test = {len(splits['train'])}/{len(splits['valid'])}/"
               f"{len(splits['test'])} episodes ({how}); materials {', '.join(m['name'] for m in conv.materials)}; "
               f"dt {conv.dt:.6g} s"]
    summary += [f"bag2data: note: {e['source']}: {e['report']}" for e in entries.values() if not e["clean"]]
    return summary


def convert(args, work: Path) -> tuple[int, list[str], list[str]]:
    """Convert into `work`; returns (episodes written, bad lines, summary lines)."""
    topics = TopicNames(gt=args.gt_topic, grippers=args.gripper_topic, container=args.container_topic,
                        clock=args.clock_topic, scene_info=args.scene_info_topic)
    bad: list[str] = []
    bags = find_bags(args.inputs, problems=bad)
    (work / "episodes").mkdir(parents=True)
    conv = _Converter(args, work, topics)
    conv.add_all(bags, bad)
    if not conv.entries:
        return 0, bad, []
    splits = _assign_splits(args, conv.entries)
    stats = _train_stats(work, conv.entries, splits["train"])
    meta = _dataset_meta(args, conv, splits, stats)
    (work / "dataset.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return len(conv.entries), bad, _summary(args, conv, splits, len(bad))


def _check_args(args) -> str | None:
    """A usage problem as one line (and the parsed scene file on args), or None."""
    args.scene_parsed = None
    missing = [name for name, value in (("INPUTS", args.inputs), ("-o/--output", args.output)) if not value]
    if missing:
        return f"the following arguments are required: {', '.join(missing)} (or --scene-template)"
    if args.scene is None:
        return None
    given = [f"--{k.replace('_', '-')}" for k in ("material_kind", "spacing") if getattr(args, k) is not None]
    if given:
        return (f"{', '.join(given)} describe bags without a scene; with --scene put them in {args.scene} "
                f"(materials[].kind, spacing)")
    try:
        args.scene_parsed = load_scene_file(args.scene)
    except SceneError as err:
        return str(err)
    return None


def _install(work: Path, out: Path) -> None:
    old = out.parent / f"{out.name}.old-{os.getpid()}"
    if out.exists():
        out.rename(old)
    try:
        work.rename(out)
    except BaseException:
        if old.exists() and not out.exists():
            old.rename(out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as err:
        print(err, file=sys.stderr)
        return EXIT_FAIL
    except SystemExit as exc:  # --help (0)
        return int(exc.code or 0)
    if args.scene_template:
        _say(TEMPLATE.rstrip("\n"), sys.stdout)
        return EXIT_OK
    problem = _check_args(args)
    if problem:
        if not args.inputs or args.output is None:
            parser.print_usage(sys.stderr)
        print(f"bag2data: {problem}", file=sys.stderr)
        return EXIT_FAIL
    out: Path = args.output
    if any(f < 0 for f in args.split) or sum(args.split) <= 0:
        print(f"bag2data: --split needs 3 non-negative fractions with a positive sum, got {args.split}",
              file=sys.stderr)
        return EXIT_FAIL
    if out.exists():
        if not args.force:
            print(f"bag2data: {out} exists; pass --force to replace it", file=sys.stderr)
            return EXIT_FAIL
        if not (out / "dataset.json").is_file() and (not out.is_dir() or any(out.iterdir())):
            print(f"bag2data: {out} exists and is not a dataset; refusing to replace it even with --force",
                  file=sys.stderr)
            return EXIT_FAIL
    if not out.parent.is_dir():
        print(f"bag2data: parent folder {out.parent} of {out} does not exist", file=sys.stderr)
        return EXIT_FAIL
    work = out.parent / f"{out.name}.tmp-{os.getpid()}"
    shutil.rmtree(work, ignore_errors=True)
    try:
        written, bad, summary = convert(args, work)
        if written:
            _install(work, out)
    except KeyboardInterrupt:
        shutil.rmtree(work, ignore_errors=True)
        _say("bag2data: interrupted; nothing written", sys.stderr)
        return 130
    except OSError as err:
        shutil.rmtree(work, ignore_errors=True)
        _say(f"bag2data: cannot write {out}: {err}", sys.stderr)
        return EXIT_FAIL
    finally:
        shutil.rmtree(work, ignore_errors=True)
    # the dataset is in place: from here on only reporting
    for line in bad:
        _say(line, sys.stderr)
    if not written:
        _say(f"bag2data: no bag converted ({len(bad)} bad input(s)); nothing written", sys.stderr)
        return EXIT_FAIL
    for line in summary + [f"bag2data: wrote {out} ({written} episode(s))"]:
        _say(line, sys.stdout)
    if bad:
        _say(f"bag2data: {len(bad)} input(s) were bad (listed above)", sys.stderr)
        return EXIT_PARTIAL
    return EXIT_OK


def _say(line: str, stream) -> None:
    """Print, ignoring a closed pipe (`bag2data ... | head`)."""
    try:
        print(line, file=stream, flush=True)
    except (BrokenPipeError, ValueError):
        pass

if __name__ == "__main__":
    sys.exit(main())
