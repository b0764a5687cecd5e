"""The buffers of one fused CPU forward (tie.TIE._blocks_fast), kept from step to step.

A forward used to allocate every GEMM output and take its numpy view once per block
(about 30 of each per step), at new addresses each step. These are allocated once per
padded shape and thread (the node's live twin and a preview on a node thread can run
forwards at the same time) and reused; the GEMMs write into them (torch.mm out=).
Rows past the batch's (GEMM padding) are zeroed by begin(): they are never senders,
so whatever the blocks leave there never reaches a real row.
"""
from __future__ import annotations

import threading

import numpy as np
import torch

from . import kernels

_LOCAL = threading.local()


class ForwardBuffers:
    def __init__(self, rows: int, kinematic_rows: int, width: int, ffn: int, dtype: torch.dtype, implicit: bool):
        self.key = (rows, kinematic_rows, width, ffn, dtype, implicit)
        self.rows, self.dtype = rows, dtype
        D, a = width, kernels.as_array
        same = dtype == torch.float32           # then the GEMM operands are the float32 buffers
        self.v = torch.zeros(rows, D)
        self.vg = self.v if same else torch.zeros(rows, D, dtype=dtype)
        self.pos = torch.zeros(rows, 3)
        self.att = torch.zeros(rows, D, dtype=dtype)
        self.wide = torch.zeros(rows, 3 * D, dtype=dtype)     # [q r s] / [q k v] GEMM output
        self.y = torch.zeros(rows, D, dtype=dtype)            # projection and FFN outputs
        self.h = torch.zeros(rows, ffn, dtype=dtype)
        self.q = np.zeros((rows, D), np.float32)
        self.k = self.val = None
        self.rs = self.rsg = self.m = None
        if implicit:   # [r; s], s with a row per kinematic token after its `rows` rows
            self.rs = torch.zeros(2 * rows + kinematic_rows, D)
            self.rsg = self.rs[:2 * rows] if same else torch.zeros(2 * rows, D, dtype=dtype)
            self.m = torch.zeros(2 * rows, D, dtype=dtype)
        else:
            self.k, self.val = np.zeros((rows, D), np.float32), np.zeros((rows, D), np.float32)
        self.np = {name: a(t) for name, t in vars(self).items() if isinstance(t, torch.Tensor)}
        self.r = self.s = None

    def begin(self, used: int, kinematic: int) -> None:
        """Start a forward of `used` real rows and `kinematic` kinematic sender rows
        (kernels.input_rows then fills v, r, s and their GEMM copies, padding zeroed)."""
        self.pos[used:] = 0.0
        self.att[used:] = 0.0
        if self.rs is not None:
            rows = self.rows
            self.r, self.s = self.rs[:rows], self.rs[rows:2 * rows + kinematic]
            self.np["r"], self.np["s"] = self.r.numpy(), self.s.numpy()


def buffers(rows: int, kinematic: int, width: int, ffn: int, dtype: torch.dtype, implicit: bool) -> ForwardBuffers:
    """This thread's buffers for the shape; kinematic rows are rounded up so that a
    changing kinematic token count does not reallocate every step."""
    cap = 0 if kinematic == 0 else max(64, 1 << (kinematic - 1).bit_length())
    key = (rows, cap, width, ffn, dtype, implicit)
    buf = getattr(_LOCAL, "buffers", None)
    if buf is None or buf.key != key:
        buf = ForwardBuffers(rows, cap, width, ffn, dtype, implicit)
        _LOCAL.buffers = buf
    return buf
