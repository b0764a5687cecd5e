"""Learned particle simulators: TIE / TIE+ (and ablations A-C) and a GNS baseline.

    cfg = ModelConfig(radius=0.05)                 # or ModelConfig.paper(radius=0.08)
    model = build_model(cfg, ["water", "cube"])
    batch = make_batch([SceneInput(...)], cfg, stats, num_materials=2)
    pred = model(batch)                            # (num_dynamic, 3) normalised
    v_next = denormalise(pred, stats, cfg, batch.current_velocity)
"""
from __future__ import annotations

from torch import nn

from .batch import (ABSTRACT, DYNAMIC, KINEMATIC, SceneInput, StepBatch, denormalise,
                    make_batch, normalise_target)
from .config import ModelConfig
from .gns import GNS
from .tie import TIE


def build_model(cfg: ModelConfig, materials: list[str], bf16: bool = False) -> nn.Module:
    """The model for `cfg`; bf16=True runs its GEMMs in bfloat16 (model.bf16, a run-time
    setting: it changes no parameter and is not part of the config)."""
    if not materials:
        raise ValueError("materials must name at least one material")
    if cfg.kind == "tie":
        return TIE(cfg, materials, bf16=bf16)
    if cfg.kind == "gns":
        return GNS(cfg, materials, bf16=bf16)
    raise ValueError(f"unknown model kind {cfg.kind!r}")


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


__all__ = ["ModelConfig", "SceneInput", "StepBatch", "make_batch", "denormalise",
           "normalise_target", "build_model", "count_parameters", "TIE", "GNS",
           "DYNAMIC", "KINEMATIC", "ABSTRACT"]
