"""The report's subjects: the domains and model families it knows, and the checkpoints
it finds (run folders <runs>/<domain>_<model>[_<size>][_seed<N>]/ and the shipped ones),
each with its size, seed, network and training budget as stored in the checkpoint; a
run's best_rollout_<N>min.pt (what an N-minute run of it selected) is an entry of its own."""
from __future__ import annotations

import csv
import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch

from tie_ros.sim import checkpoint

REPO = Path(__file__).resolve().parents[2]
DOMAINS = ("fluid_fall", "fluid_shake", "rice_grip", "box_bath")        # the paper's column order
TITLES = {"fluid_fall": "FluidFall", "fluid_shake": "FluidShake", "rice_grip": "RiceGrip", "box_bath": "BoxBath"}
# model key in the run name -> label, ablation configuration (paper Table 3) or None
FAMILIES = {"tie_plus": ("TIE+", "D"), "tie": ("TIE", "C"), "implicit": ("Implicit edges", "B"),
            "transformer": ("Transformer", "A"), "gns": ("GNS", None)}
CHECKPOINT_FILES = ("best_rollout.pt", "best.pt")   # preference order inside a run folder
SNAPSHOT_FILE = re.compile(r"best_rollout_(\d+(?:\.\d+)?)min\.pt")   # train's snapshot_minutes=N keeps one
SEED_SUFFIX = re.compile(r"(.+)_seed(\d+)")


@dataclass
class Entry:
    """One checkpoint found under a runs folder."""

    domain: str
    family: str
    size: str
    name: str          # the run folder's name
    path: str
    parameters: int = 0
    budget: str = ""
    budget_facts: dict = field(default_factory=dict)
    arch: str = ""     # size of the network, from the checkpoint's model_config
    seed: int | None = None                # from a trailing _seed<N> of the run name
    snapshot_minutes: float | None = None  # best_rollout_<N>min.pt: an N-minute run's selection

    @property
    def label(self) -> str:
        base = FAMILIES.get(self.family, (self.family, None))[0]
        # a sweep's variant follows the size: small_unroll3 -> "TIE+ (small, unroll3)"
        return base if self.size in ("", "default") else f"{base} ({self.size.replace('_', ', ')})"

    @property
    def run(self) -> str:
        """The run folder's name (a snapshot entry's name adds @<N>min)."""
        return self.name.split("@")[0]

    @property
    def run_label(self) -> str:
        """The label with what tells this checkpoint from its group's others: seed and budget."""
        seed = "" if self.seed is None else f", seed {self.seed}"
        snap = "" if self.snapshot_minutes is None else f", at {self.snapshot_minutes:g} min"
        return self.label + seed + snap

    @property
    def budget_label(self) -> str:
        """The training budget this checkpoint stands for, as stored: '30 CPU-min, 1 thread'."""
        return budget_label(self.budget_facts)


def budget_label(facts: dict) -> str:
    """'30 CPU-min, 1 thread' from describe_budget's facts (max_minutes, budget_clock,
    threads; a snapshot's own minutes), or the step limit when there is no time budget."""
    minutes = facts.get("budget_minutes")
    if not minutes:
        return f"{facts['max_steps']} steps" if facts.get("max_steps") else "no time budget"
    text = f"{minutes:g} {'CPU-min' if facts.get('budget_clock') == 'cpu' else 'wall-clock min'}"
    threads, device = facts.get("threads"), facts.get("device")
    if device and device != "cpu":
        text += f", {device}"
    elif threads is not None:
        text += ", all cores" if threads == 0 else f", {threads} thread" + ("s" if threads > 1 else "")
    if facts.get("snapshot_of"):
        text += f" (snapshot of a {facts['snapshot_of']:g}-min run)"
    return text


def split_seed(name: str) -> tuple[str, int | None]:
    """'fluid_shake_tie_small_seed1' -> ('fluid_shake_tie_small', 1); no _seed<N>: (name, None)."""
    m = SEED_SUFFIX.fullmatch(name)
    return (m.group(1), int(m.group(2))) if m else (name, None)


def parse_run_name(name: str):
    """'fluid_shake_tie_plus_small' -> ('fluid_shake', 'tie_plus', 'small'); None if unknown.
    A trailing _seed<N> is not part of the size (split_seed reads it)."""
    name = split_seed(name)[0]
    for domain in sorted(DOMAINS, key=len, reverse=True):
        if not name.startswith(domain + "_"):
            continue
        rest = name[len(domain) + 1:]
        for family in sorted(FAMILIES, key=len, reverse=True):
            if rest == family:
                return domain, family, ""
            if rest.startswith(family + "_"):
                return domain, family, rest[len(family) + 1:]
    return None


def _budget_facts(ckpt: checkpoint.Checkpoint, last: checkpoint.Checkpoint | dict | None,
                  snapshot_minutes: float | None) -> dict:
    """What the checkpoint stores about its training (see describe_budget)."""
    tc = ckpt.train_config or {}
    met = ckpt.metrics
    data = ckpt.data_summary
    facts = {"epoch": met.get("epoch", ckpt.training.get("epoch")), "step": met.get("step", ckpt.training.get("step")),
             "batch_size": tc.get("batch_size"), "max_minutes": tc.get("max_minutes"), "max_steps": tc.get("max_steps"),
             # runs from before budget_clock existed counted wall time
             "budget_clock": tc.get("budget_clock", "wall"),
             "budget_minutes": snapshot_minutes or tc.get("max_minutes") or None,
             "snapshot_of": tc.get("max_minutes") if snapshot_minutes else None,
             "train_seconds": ckpt.training.get("train_seconds") or met.get("train_seconds"),
             "train_cpu_seconds": training_cpu(ckpt),
             "valid_loss": met.get("valid_loss"), "valid_rollout_m3se": met.get("valid_rollout_m3se"),
             "valid_rollout_steps": met.get("valid_rollout_steps"), "valid_rollouts": tc.get("valid_rollouts"),
             "train_episodes": data.get("train_episodes"), "train_frames": data.get("train_frames"),
             "threads": tc.get("threads"), "device": tc.get("device"), "cpu": ckpt.training.get("cpu")}
    if isinstance(last, dict):     # the run's train_log.csv (a kept run without last.pt)
        facts.update(last)
    elif last is not None:
        lm = last.metrics
        facts["trained_steps"] = lm.get("step", last.training.get("step"))
        facts["trained_seconds"] = last.training.get("train_seconds") or lm.get("train_seconds") or 0.0
        facts["trained_cpu_seconds"] = training_cpu(last)
    return facts


def logged_run(folder: Path) -> dict | None:
    """The whole run's steps and seconds from the last row of its train_log.csv (a run
    kept without last.pt, as scripts/train_comparison.sh keeps them), or None."""
    try:
        rows = list(csv.DictReader((Path(folder) / "train_log.csv").open()))
        row = rows[-1]
        return {"trained_steps": int(row["step"]), "trained_seconds": float(row["seconds"]),
                "trained_cpu_seconds": float(row["train_cpu_seconds"])}
    except (OSError, IndexError, KeyError, ValueError):
        return None


def training_cpu(ckpt: checkpoint.Checkpoint) -> float | None:
    """CPU seconds in training steps, what budget_clock=cpu counts: the run's CPU time
    less its validation's."""
    def stored(key):
        return ckpt.training.get(key) or ckpt.metrics.get(key)
    total = stored("train_cpu_seconds")
    return None if total is None else total - (stored("validation_cpu_seconds") or 0.0)


def _trained_text(facts: dict) -> str:
    """How long the run (or, without last.pt, this checkpoint) trained."""
    cpu = facts.get("trained_cpu_seconds") if "trained_steps" in facts else facts.get("train_cpu_seconds")
    cpu_text = f" ({cpu / 60:.1f} CPU-min)" if cpu and facts["budget_clock"] == "cpu" else ""
    if facts.get("snapshot_of"):
        used = cpu if facts["budget_clock"] == "cpu" else facts.get("train_seconds")
        unit = "CPU-min" if facts["budget_clock"] == "cpu" else "min"
        return (f"what a {facts['budget_minutes']:g}-min run selected (best_rollout_{facts['budget_minutes']:g}min.pt "
                f"of a {facts['snapshot_of']:g}-min run): step {facts['step']} (epoch {facts['epoch']}"
                + (f", after {used / 60:.1f} {unit}" if used else "") + ")")
    if facts.get("trained_steps") is not None:
        return (f"trained {facts['trained_steps']} steps x batch {facts['batch_size']} in "
                f"{facts['trained_seconds'] / 60:.1f} min{cpu_text}; this checkpoint from step {facts['step']} "
                f"(epoch {facts['epoch']})")
    parts = []
    if facts["step"] is not None:
        parts.append(f"{facts['step']} steps x batch {facts['batch_size']} (epoch {facts['epoch']})")
    if facts["train_seconds"]:
        parts.append(f"{facts['train_seconds'] / 60:.1f} min{cpu_text}")
    return "; ".join(parts)


def describe_budget(ckpt: checkpoint.Checkpoint, last: checkpoint.Checkpoint | None = None,
                    snapshot_minutes: float | None = None) -> tuple[str, dict]:
    """The training budget as stored in the checkpoint (train_config, metrics, data_summary);
    `last`: the run's last.pt, whose step count is the whole run's (the best checkpoint
    may be from an earlier epoch); `snapshot_minutes`: the checkpoint is the run's
    best_rollout_<N>min.pt, whose budget is N minutes, not the run's."""
    facts = _budget_facts(ckpt, last, snapshot_minutes)
    parts = [p for p in [_trained_text(facts)] if p]
    if facts["budget_minutes"]:
        parts.append(f"budget {facts['budget_minutes']:g} {'CPU-' if facts['budget_clock'] == 'cpu' else ''}min")
    if facts["device"]:
        parts.append(f"{facts['device']}" + (f", {facts['threads']} thread(s)" if facts["threads"] else "")
                     + (f" of {facts['cpu']}" if facts["cpu"] else ""))
    if facts["valid_rollout_m3se"] is not None:
        parts.append(f"validation rollout M3SE {facts['valid_rollout_m3se']:.3g} over {facts['valid_rollout_steps']} steps")
    if facts["train_episodes"] is not None:
        parts.append(f"{facts['train_episodes']} train episodes / {facts['train_frames']} frames")
    return "; ".join(parts) or "not recorded", facts


def short_of_budget(e: Entry) -> str | None:
    """A note when a run trained for less than its time budget (still training, or stopped
    by epochs or max_steps first): its numbers are not the budget's."""
    f = e.budget_facts
    if e.snapshot_minutes is not None or not f.get("budget_minutes") or f.get("trained_steps") is None:
        return None
    cpu = f["budget_clock"] == "cpu"
    trained = (f.get("trained_cpu_seconds") if cpu else f.get("trained_seconds")) or 0.0
    if trained >= 0.99 * 60 * f["budget_minutes"]:
        return None
    return (f"{e.name}: trained {trained / 60:.1f} of its {e.budget_label} (still training, or stopped by epochs or "
            "max_steps): its numbers are not at that budget; --exclude it until it is done")


def describe_arch(mc: dict) -> str:
    if mc.get("kind") == "gns":
        return f"GNS latent {mc.get('gns_latent')}, {mc.get('gns_steps')} message-passing steps"
    return (f"{mc.get('attention')} attention, width {mc.get('hidden')}, {mc.get('heads')} heads, "
            f"{mc.get('blocks')} blocks" + (", abstract particles" if mc.get("abstract_particles") else ""))


def _entry(domain, family, size, name, path: Path, ckpt: checkpoint.Checkpoint, seed: int | None = None,
           snapshot_minutes: float | None = None) -> Entry:
    last = None
    if snapshot_minutes is None and Path(path).name != "last.pt":
        try:
            last = checkpoint.Checkpoint.load(Path(path).parent / "last.pt")
        except checkpoint.CheckpointError:   # none (a kept run) or unreadable: the log's record
            last = logged_run(Path(path).parent)
    budget, facts = describe_budget(ckpt, last, snapshot_minutes)
    return Entry(domain, family, size, name, str(path), ckpt.parameters, budget, facts,
                 describe_arch(dataclasses.asdict(ckpt.model_config)), seed, snapshot_minutes)


def _same_weights(path: str, ckpt: checkpoint.Checkpoint) -> bool:
    other = checkpoint.Checkpoint.load(path).state_dict
    mine = ckpt.state_dict
    return other.keys() == mine.keys() and all(torch.equal(other[k], mine[k]) for k in mine)


def _snapshots(folder: Path, budgets, notes: list[str]) -> list[tuple[float, Path]]:
    """The run's best_rollout_<N>min.pt files as (N, path): those of `budgets` (minutes;
    None: every one found), with a note for each asked for and missing."""
    found = {}
    for path in sorted(folder.glob("best_rollout_*min.pt")):
        m = SNAPSHOT_FILE.fullmatch(path.name)
        if m is None:
            notes.append(f"{path}: not a best_rollout_<minutes>min.pt name, left out (rename or remove it)")
        else:
            found[float(m.group(1))] = path
    if budgets is None:
        return sorted(found.items())
    for minutes in budgets:
        if minutes not in found:
            notes.append(f"{folder}: no best_rollout_{minutes:g}min.pt (train it with snapshot_minutes={minutes:g})")
    return [(m, found[m]) for m in budgets if m in found]


def _load(path: Path, notes: list[str]) -> checkpoint.Checkpoint | None:
    try:
        return checkpoint.Checkpoint.load(path)
    except checkpoint.CheckpointError as err:
        notes.append(f"{path}: {err}")
        return None


def _folder_entries(folder: Path, parsed: tuple, files, budgets, notes: list[str]) -> list[Entry]:
    """One run folder's entries: its checkpoint (the first of `files` there) and its
    best_rollout_<N>min.pt snapshots (see _snapshots)."""
    seed = split_seed(folder.name)[1]
    entries = []
    found = next((folder / f for f in files if (folder / f).is_file()), None)
    if found is None:
        notes.append(f"{folder}: no {' or '.join(files)} (training not finished or failed)")
    elif (ckpt := _load(found, notes)) is not None:
        entries.append(_entry(*parsed, folder.name, found, ckpt, seed))
        short = short_of_budget(entries[-1])
        if short:
            notes.append(short)
    for minutes, path in _snapshots(folder, budgets, notes):
        if (ckpt := _load(path, notes)) is not None:
            entries.append(_entry(*parsed, f"{folder.name}@{minutes:g}min", path, ckpt, seed, minutes))
    return entries


def _run_entries(runs_dirs: list[Path], domains, files, budgets, notes: list[str]) -> list[Entry]:
    """The entries of every run folder with a known name (see _folder_entries)."""
    entries = []
    for runs in runs_dirs:
        if not Path(runs).is_dir():
            notes.append(f"runs folder {runs} does not exist")
            continue
        for folder in sorted(Path(runs).iterdir()):
            parsed = parse_run_name(folder.name) if folder.is_dir() else None
            if parsed is None or parsed[0] not in domains:
                continue
            if split_seed(folder.name)[1] is None and re.search(r"_seed[^_]*$", folder.name):
                notes.append(f"{folder}: the seed in its name is not a number, left out (name it "
                             "<domain>_<model>[_<size>]_seed<N>, N = 0, 1, ...)")
                continue
            entries += _folder_entries(folder, parsed, files, budgets, notes)
    return entries


def _shipped_entries(domains, runs: list[Entry], notes: list[str]) -> list[Entry]:
    """The shipped checkpoints, less those with the weights of one already found."""
    entries, seen = [], set()
    for folder in checkpoint.shipped_dirs():
        for path in sorted(Path(folder).glob("*.pt")) if Path(folder).is_dir() else []:
            parsed = parse_run_name(path.stem)
            if parsed is None or parsed[0] not in domains or path.stem in seen:
                continue
            seen.add(path.stem)
            try:
                ckpt = checkpoint.Checkpoint.load(path)
            except checkpoint.CheckpointError as err:
                notes.append(f"{path}: {err}")
                continue
            same = next((e for e in runs + entries if e.domain == parsed[0] and _same_weights(e.path, ckpt)), None)
            if same is not None:   # an export of a run already found: evaluate it once
                notes.append(f"shipped {path.name} has the weights of {same.name} ({Path(same.path).name}): "
                             "evaluated once, under the run's name")
                continue
            entries.append(_entry(parsed[0], parsed[1], "shipped", f"{path.stem} (shipped)", path, ckpt))
    return entries


def discover(runs_dirs: list[Path], domains=DOMAINS, files=CHECKPOINT_FILES, shipped: bool = True,
             budgets=None) -> tuple[list[Entry], list[str]]:
    """Checkpoints <runs>/<domain>_<model>[_<size>][_seed<N>]/<file> (the first of `files`
    that exists: best_rollout.pt is the epoch with the best validation rollouts, best.pt
    the best one-step validation loss), each run's best_rollout_<N>min.pt for N in
    `budgets` (minutes; None: all there are, (): none), the shipped ones
    (tie_ros/checkpoints/<domain>_<model>.pt) when `shipped`, and notes on run folders
    without a checkpoint."""
    notes: list[str] = []
    entries = _run_entries(runs_dirs, domains, files, budgets, notes)
    if shipped:
        entries += _shipped_entries(domains, entries, notes)
    order = {f: i for i, f in enumerate(FAMILIES)}
    # the same configuration's budgets (full first) and seeds next to each other
    entries.sort(key=lambda e: (DOMAINS.index(e.domain), order[e.family], e.size == "shipped", e.parameters, e.size,
                                e.snapshot_minutes is not None, -(e.snapshot_minutes or 0),
                                -1 if e.seed is None else e.seed))
    return entries, notes
