"""ModelConfig: every model default lives here. Stored inside checkpoints (to_dict).
The architecture only: how a built model runs (GEMM precision, device) is given to
build_model and never stored (sim.checkpoint.RuntimeOptions)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from tie_ros.core import configs

KINDS = ("tie", "gns")
ATTENTIONS = ("transformer", "implicit", "tie")
TARGETS = ("velocity", "acceleration")


@dataclass
class ModelConfig:
    kind: str = "tie"                 # "tie" (all transformer variants) | "gns"
    # "transformer" = A (masked MHA), "implicit" = B (implicit edges, no norm),
    # "tie" = C (implicit edges + normalisation, eq. 15-17); C + abstract = D (TIE+)
    attention: str = "tie"            # "transformer" (A) | "implicit" (B) | "tie" (C; D with abstract)
    abstract_particles: bool = True   # one learnable token per material (TIE+)
    hidden: int = 128                 # token width
    heads: int = 8                    # attention heads (hidden must divide by it)
    blocks: int = 4                   # transformer blocks
    ffn: int = 256                    # feed-forward width in each block
    history: int = 3                  # past velocities fed (paper mode: 1)
    target: str = "acceleration"      # "velocity" (paper) | "acceleration" (GNS)
    # no absolute coordinates in tokens; W_p p_i enters r_i and -W_p p_j enters s_j,
    # so every implicit edge carries W_p (p_i - p_j). False = paper mode: z-scored
    # absolute positions in the input token.
    translation_invariant: bool = True  # no absolute coordinates in the tokens (see above)
    rs_layernorm: bool = False        # LayerNorm on r and s each block (authors' code; paper mode only)
                                      # breaks translation invariance, so paper mode only
    input_noise: float = 3e-4         # std of the training input noise on the velocity history (m/s)
                                      # (used by the trainer, in velocity units m/s)
    # interaction radius R in metres; None: the dataset's (dataset.json radius, else 1.8
    # spacings). A checkpoint always stores the radius it was trained with.
    radius: float | None = None       # interaction radius in m (None: the dataset's)
    # give each particle the vector from the nearest wall/gripper surface point and a
    # closeness, zero beyond R (tie_ros.core.constraints.boundary_features)
    boundary_features: bool = False   # nearest-wall vector and closeness as inputs
    max_neighbours: int | None = None  # cap on neighbours per particle (None: all within R)
    eps: float = 1e-5                 # sigma^2 epsilon (authors: 1e-5)
    gns_steps: int = 4                # GNS message-passing steps
    gns_latent: int = 128             # GNS latent width
    gns_mlp_layers: int = 2           # hidden layers per GNS MLP
    gns_material_embedding: int = 16  # GNS material embedding width

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if self.attention not in ATTENTIONS:
            raise ValueError(f"attention must be one of {ATTENTIONS}, got {self.attention!r}")
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {self.target!r}")
        if self.hidden % self.heads:
            raise ValueError("hidden must be divisible by heads")
        if self.history < 1:
            raise ValueError("history must be >= 1")
        if self.radius is not None and not self.radius > 0:
            raise ValueError("radius must be > 0 (or left out: the dataset's)")
        if self.translation_invariant and self.rs_layernorm:
            raise ValueError("rs_layernorm breaks translation invariance; "
                             "set translation_invariant=False (paper mode) to use it")

    @property
    def uses_abstract(self) -> bool:
        return self.kind == "tie" and self.abstract_particles

    @classmethod
    def paper(cls, **overrides) -> "ModelConfig":
        """The paper's TIE+: absolute z-scored position + velocity in the token,
        one-hot attributes, velocity target, r/s LayerNorms, abstract particles."""
        base = dict(kind="tie", attention="tie", abstract_particles=True, history=1,
                    target="velocity", translation_invariant=False, rs_layernorm=True,
                    input_noise=0.0)
        base.update(overrides)
        return cls(**base)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "ModelConfig":
        return configs.from_dict(cls, data)
