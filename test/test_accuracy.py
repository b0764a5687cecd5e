"""Accuracy regression tests: every shipped checkpoint on its bundled bag stays within a
stated band of the errors docs/shipped_accuracy.md reports for it (written by
`python -m tie_ros.tools.accuracy`), and no particle leaves the container or enters a gripper.
The bands are tight enough that the usual ways to break inference fail them; the
perturbation tests below show that they do."""
from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import pytest
import torch

from tie_ros.tools import accuracy

REPO = Path(__file__).resolve().parents[1]
REPORTED = json.loads((REPO / "docs" / "shipped_accuracy.json").read_text())
ONE_STEP_BAND = 0.03    # one step from the truth: deterministic up to float rounding
FULL_BAND = 0.30        # whole rollouts: chaotic at the rounding level on other CPUs (AVX2 vs AVX512)
torch.set_num_threads(1)


def within(measured: dict, reported: dict) -> list[str]:
    """What is out of band (empty: all within)."""
    out = []
    for key, band in (("one_step_m3se", ONE_STEP_BAND), ("full_m3se", FULL_BAND)):
        if abs(measured[key] - reported[key]) > band * reported[key]:
            out.append(f"{key} {measured[key]:.4g} vs reported {reported[key]:.4g} (band {band:.0%})")
    for key in ("outside_container_max", "inside_gripper_max"):
        if measured[key]:
            out.append(f"{key} {measured[key]}")
    return out


@pytest.fixture(scope="module", params=accuracy.DOMAINS)
def shipped(request):
    return request.param, *accuracy.shipped(request.param)


def test_accuracy_of_each_shipped_checkpoint_on_its_bundled_bag(shipped):
    domain, ckpt, episode = shipped
    measured = accuracy.measure(ckpt, episode)
    assert within(measured, REPORTED[domain]) == [], (domain, measured)


def identity_stats(ckpt):
    return dataclasses.replace(ckpt, stats={k: [0.0] * 3 if k.endswith("_mean") else [1.0] * 3 for k in ckpt.stats})


def doubled_dt(ckpt):
    return dataclasses.replace(ckpt, dt=2 * ckpt.dt)


@pytest.mark.parametrize("perturb", [identity_stats, doubled_dt])
def test_accuracy_bands_catch_a_broken_normalisation_or_time_step(shipped, perturb):
    domain, ckpt, episode = shipped
    assert within(accuracy.measure(perturb(ckpt), episode, one_step_frames=10), REPORTED[domain]), domain


def test_accuracy_bands_catch_swapped_materials():
    ckpt, episode = accuracy.shipped("box_bath")
    bad = copy.deepcopy(ckpt)
    (a, b) = bad.materials
    a.name, b.name = b.name, a.name          # water labelled rigid and the cube fluid
    assert within(accuracy.measure(bad, episode, one_step_frames=10), REPORTED["box_bath"])
