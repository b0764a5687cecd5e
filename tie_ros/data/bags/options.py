"""What the bag reader is told (ReadOptions: a scene file to use instead of the bag's
own scene info, and what a bag without any scene cannot tell) and what it tells back
(ReadReport: everything it found and did besides plain decoding)."""
from __future__ import annotations

from dataclasses import dataclass, field

from tie_ros.core.episode import BoxShape
from tie_ros.data.scene_file import Scene


@dataclass
class ReadOptions:
    """`scene` replaces the bag's own scene info; the rest is used only for what a bag
    without any scene cannot tell."""
    domain: str = "unknown"
    material_kind: str = "fluid"           # kind of every material_<k>
    spacing: float | None = None           # None: median nearest-neighbour distance of frame 0
    dt: float | None = None                # None: median spacing of the ground-truth stamps
    gripper_shapes: list[BoxShape] | None = None
    container_walls: list[BoxShape] | None = None
    scene: Scene | None = None             # a scene file (scene_file.load_scene_file): replaces the bag's own


@dataclass
class ReadReport:
    """What read_episode found and did besides plain decoding."""
    path: str
    frames: int = 0
    particles: int = 0
    scene_info: str = "topic"                                # "topic" | "custom_data" | "absent"
    duplicates: dict[str, int] = field(default_factory=dict)  # topic -> messages dropped (same stamp)
    out_of_order: dict[str, int] = field(default_factory=dict)  # topic -> messages older than a predecessor
    gaps: list[tuple[float, float, int]] = field(default_factory=list)  # (stamp before, stamp after, frames missing)
    frames_without_inputs: list[float] = field(default_factory=list)    # stamps of clouds lacking a pose
    dropped_frames: int = 0                                   # frames cut away to keep one contiguous run
    velocities_from_differences: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def clean(self) -> bool:
        return not (self.duplicates or self.out_of_order or self.gaps or self.frames_without_inputs
                    or self.dropped_frames or self.velocities_from_differences or self.scene_info == "absent")

    def summary(self) -> str:
        parts = [f"{self.frames} frames x {self.particles} particles", f"scene info: {self.scene_info}"]
        if self.duplicates:
            parts.append("duplicates " + ", ".join(f"{t}: {n}" for t, n in self.duplicates.items()))
        if self.out_of_order:
            parts.append("out of order " + ", ".join(f"{t}: {n}" for t, n in self.out_of_order.items()))
        if self.gaps:
            parts.append(f"{len(self.gaps)} gap(s), {sum(g[2] for g in self.gaps)} frame(s) missing")
        if self.frames_without_inputs:
            parts.append(f"{len(self.frames_without_inputs)} frame(s) without input poses")
        if self.dropped_frames:
            parts.append(f"{self.dropped_frames} frame(s) dropped (kept the longest contiguous run)")
        if self.velocities_from_differences:
            parts.append("velocities from finite differences")
        parts.extend(self.notes)
        return "; ".join(parts)
