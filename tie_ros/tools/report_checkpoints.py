"""The report's subjects: the domains and model families it knows, and the checkpoints
it finds (run folders <runs>/<domain>_<model>[_<size>]/ and the shipped ones), each with
its size, network and training budget as stored in the checkpoint."""
from __future__ import annotations

import dataclasses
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

    @property
    def label(self) -> str:
        base = FAMILIES.get(self.family, (self.family, None))[0]
        return base if self.size in ("", "default") else f"{base} ({self.size})"


def parse_run_name(name: str):
    """'fluid_shake_tie_plus_small' -> ('fluid_shake', 'tie_plus', 'small'); None if unknown."""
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


def describe_budget(ckpt: checkpoint.Checkpoint, last: checkpoint.Checkpoint | None = None) -> tuple[str, dict]:
    """The training budget as stored in the checkpoint (train_config, metrics, data_summary);
    `last`: the run's last.pt, whose step count is the whole run's (the best checkpoint
    may be from an earlier epoch)."""
    tc = ckpt.train_config or {}
    met = ckpt.metrics
    data = ckpt.data_summary
    facts = {"epoch": met.get("epoch", ckpt.training.get("epoch")), "step": met.get("step", ckpt.training.get("step")),
             "batch_size": tc.get("batch_size"), "max_minutes": tc.get("max_minutes"),
             "train_seconds": ckpt.training.get("train_seconds") or met.get("train_seconds"),
             "valid_loss": met.get("valid_loss"), "valid_rollout_m3se": met.get("valid_rollout_m3se"),
             "valid_rollout_steps": met.get("valid_rollout_steps"),
             "train_episodes": data.get("train_episodes"), "train_frames": data.get("train_frames"),
             "threads": tc.get("threads"), "device": tc.get("device")}
    if last is not None:
        lm = last.metrics
        facts["trained_steps"] = lm.get("step", last.training.get("step"))
        facts["trained_seconds"] = last.training.get("train_seconds") or lm.get("train_seconds") or 0.0
    parts = []
    if facts.get("trained_steps") is not None:
        parts.append(f"trained {facts['trained_steps']} steps x batch {facts['batch_size']} in "
                     f"{facts['trained_seconds'] / 60:.1f} min; this checkpoint from step {facts['step']} "
                     f"(epoch {facts['epoch']})")
    else:
        if facts["step"] is not None:
            parts.append(f"{facts['step']} steps x batch {facts['batch_size']} (epoch {facts['epoch']})")
        if facts["train_seconds"]:
            parts.append(f"{facts['train_seconds'] / 60:.1f} min")
    if facts["max_minutes"]:
        parts.append(f"budget {facts['max_minutes']:g} min")
    if facts["device"]:
        parts.append(f"{facts['device']}" + (f", {facts['threads']} thread(s)" if facts["threads"] else ""))
    if facts["valid_rollout_m3se"] is not None:
        parts.append(f"validation rollout M3SE {facts['valid_rollout_m3se']:.3g} over {facts['valid_rollout_steps']} steps")
    if facts["train_episodes"] is not None:
        parts.append(f"{facts['train_episodes']} train episodes / {facts['train_frames']} frames")
    return "; ".join(parts) or "not recorded", facts


def describe_arch(mc: dict) -> str:
    if mc.get("kind") == "gns":
        return f"GNS latent {mc.get('gns_latent')}, {mc.get('gns_steps')} message-passing steps"
    return (f"{mc.get('attention')} attention, width {mc.get('hidden')}, {mc.get('heads')} heads, "
            f"{mc.get('blocks')} blocks" + (", abstract particles" if mc.get("abstract_particles") else ""))


def _entry(domain, family, size, name, path: Path, ckpt: checkpoint.Checkpoint) -> Entry:
    last = None
    if Path(path).name != "last.pt" and (Path(path).parent / "last.pt").is_file():
        try:
            last = checkpoint.Checkpoint.load(Path(path).parent / "last.pt")
        except checkpoint.CheckpointError:
            last = None
    budget, facts = describe_budget(ckpt, last)
    return Entry(domain, family, size, name, str(path), ckpt.parameters, budget, facts,
                 describe_arch(dataclasses.asdict(ckpt.model_config)))


def _same_weights(path: str, ckpt: checkpoint.Checkpoint) -> bool:
    other = checkpoint.Checkpoint.load(path).state_dict
    mine = ckpt.state_dict
    return other.keys() == mine.keys() and all(torch.equal(other[k], mine[k]) for k in mine)


def _run_entries(runs_dirs: list[Path], domains, files, notes: list[str]) -> list[Entry]:
    """The checkpoint of every run folder with a known name (the first of `files` there)."""
    entries = []
    for runs in runs_dirs:
        if not Path(runs).is_dir():
            notes.append(f"runs folder {runs} does not exist")
            continue
        for folder in sorted(Path(runs).iterdir()):
            parsed = parse_run_name(folder.name) if folder.is_dir() else None
            if parsed is None or parsed[0] not in domains:
                continue
            found = next((folder / f for f in files if (folder / f).is_file()), None)
            if found is None:
                notes.append(f"{folder}: no {' or '.join(files)} (training not finished or failed)")
                continue
            try:
                ckpt = checkpoint.Checkpoint.load(found)
            except checkpoint.CheckpointError as err:
                notes.append(f"{found}: {err}")
                continue
            entries.append(_entry(*parsed, folder.name, found, ckpt))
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


def discover(runs_dirs: list[Path], domains=DOMAINS, files=CHECKPOINT_FILES,
             shipped: bool = True) -> tuple[list[Entry], list[str]]:
    """Checkpoints <runs>/<domain>_<model>[_<size>]/<file> (the first of `files` that exists:
    best_rollout.pt is the epoch with the best validation rollouts, best.pt the best
    one-step validation loss), the shipped ones (tie_ros/checkpoints/<domain>_<model>.pt)
    when `shipped`, and notes on run folders without a checkpoint."""
    notes: list[str] = []
    entries = _run_entries(runs_dirs, domains, files, notes)
    if shipped:
        entries += _shipped_entries(domains, entries, notes)
    order = {f: i for i, f in enumerate(FAMILIES)}
    entries.sort(key=lambda e: (DOMAINS.index(e.domain), order[e.family], e.size == "shipped", e.parameters))
    return entries, notes
