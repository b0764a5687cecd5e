"""Finding bags: rosbag2 folders, bare .mcap files, folders of them (one level of
train/ valid/ test/ sub-folders included) and glob patterns, resolved to bag paths."""
from __future__ import annotations

import glob as globlib
from pathlib import Path

from tie_ros.data.bags.messages import BagError


def _is_bag(path: Path) -> bool:
    return (path.is_dir() and ((path / "metadata.yaml").is_file() or any(path.glob("*.mcap")))) or \
        (path.is_file() and path.suffix == ".mcap")


def _bags_below(folder: Path, depth: int = 2) -> list[Path]:
    """The bags in `folder` and, `depth` levels down, in its sub-folders that are not
    bags themselves (e.g. train/ valid/ test/), sorted by path."""
    found = []
    for p in sorted(folder.iterdir()):
        if p.name.startswith("."):
            continue
        if _is_bag(p):
            found.append(p)
        elif p.is_dir() and depth > 1:
            found += _bags_below(p, depth - 1)
    return found


def find_bags(inputs, problems: list[str] | None = None) -> list[Path]:
    """Resolve inputs to bag paths, in order, without duplicates.

    Each input is a bag (rosbag2 folder or .mcap file), a folder of bags (its
    sub-folders holding metadata.yaml or .mcap files, and its .mcap files, sorted by
    name; and those in its sub-folders that are no bags, such as train/ valid/ test/)
    or a glob pattern.  An input that yields no bag raises BagError, or, when
    `problems` is a list, appends the error line there and goes on.
    """
    found: list[Path] = []
    seen: set[Path] = set()

    def fail(line: str):
        if problems is None:
            raise BagError(line)
        problems.append(line)

    for item in inputs:
        item = str(item)
        paths: list[Path] = []
        if any(ch in item for ch in "*?["):
            matches = [Path(m) for m in sorted(globlib.glob(item))]
            paths = [m for m in matches if _is_bag(m)]
            if not paths:
                fail(f"{item}: the pattern matches no bag ({len(matches)} match(es), none a bag folder or .mcap)")
        else:
            path = Path(item)
            if not path.exists():
                fail(f"{path}: no such file or folder; pass a rosbag2 folder, a .mcap file or a folder of bags")
                continue
            if path.is_file() or (path / "metadata.yaml").is_file():
                paths = [path]  # read_episode says what is wrong with it
            else:
                paths = _bags_below(path)
                if not paths:
                    fail(f"{path}: folder holds no bag (no metadata.yaml, no .mcap, no bag sub-folders)")
        for p in paths:
            if p.resolve() not in seen:
                seen.add(p.resolve())
                found.append(p)
    return found
