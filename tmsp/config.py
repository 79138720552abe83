"""Typed, validated configuration of the TMSP model and its training."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

TRAJ_ENCODERS = ("conv", "linear")
VARIANTS = ("full", "no_traj_enc", "no_traj", "no_image", "no_text", "camera_traj", "traj_in_image")


@dataclass
class ModelConfig:
    """The predictor's architecture (see ``tmsp.model``).

    ``use_image``/``use_text``/``use_traj`` switch inputs off for the baselines; ``traj_encoder``
    "linear" is the paper's "w/o Traj. Enc." ablation; ``camera_traj`` adds the trajectory projected
    into the camera (pixel u, v and depth) as three more trajectory channels; ``traj_glimpses``
    (beyond the paper, after its future work on the trajectory as a visual prompt) reads the image
    where the trajectory goes: features sampled at each projected TCP position become extra tokens.
    """

    # Compact by default: training 30 runs (6 variants x 5 seeds) must fit a 2-core CPU.
    d_model: int = 64
    n_heads: int = 4
    encoder_layers: int = 2
    decoder_layers: int = 2
    ff_dim: int = 256
    dropout: float = 0.1
    traj_encoder: str = "conv"
    traj_resample: int = 64  # any T is resampled to this many steps before the encoder
    traj_pool: int = 16  # d_trm: length of each channel's pooled time profile
    conv_kernel: int = 5
    mid_grid: int = 4  # side of the mid-level visual grid (8: native 8x8; 4: pooled 2x2)
    use_image: bool = True
    use_text: bool = True
    use_traj: bool = True
    camera_traj: bool = False
    traj_glimpses: bool = False
    # Dimensions of the frozen features (fixed by the encoders).
    text_dim: int = 384
    image_global_dim: int = 1280
    image_high_dim: int = 1280
    image_mid_dim: int = 112
    image_fine_dim: int = 40
    high_grid: int = 4

    def __post_init__(self) -> None:
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if self.traj_encoder not in TRAJ_ENCODERS:
            raise ValueError(f"traj_encoder must be one of {TRAJ_ENCODERS}, got {self.traj_encoder!r}")
        if not (self.use_image or self.use_traj):
            raise ValueError("at least one of use_image / use_traj must be on (the encoder needs tokens)")
        if self.mid_grid not in (4, 8):
            raise ValueError(f"mid_grid must be 4 or 8, got {self.mid_grid}")
        if self.traj_glimpses and not (self.camera_traj and self.use_image and self.use_traj):
            raise ValueError("traj_glimpses needs camera_traj, use_image and use_traj on")
        if self.traj_pool > self.traj_resample or self.traj_pool < 1:
            raise ValueError(f"traj_pool must be in [1, traj_resample={self.traj_resample}], got {self.traj_pool}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    @property
    def traj_channels(self) -> int:
        """Trajectory input channels: the 8 TCP channels, plus 3 projected camera channels with ``camera_traj``."""
        return 8 + (3 if self.camera_traj else 0)

    @classmethod
    def for_variant(cls, variant: str, **overrides: Any) -> ModelConfig:
        """The config of a named row of the results table."""
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        switches: dict[str, dict[str, Any]] = dict(
            full={},
            no_traj_enc=dict(traj_encoder="linear"),
            no_traj=dict(use_traj=False),
            no_image=dict(use_image=False),
            no_text=dict(use_text=False),
            camera_traj=dict(camera_traj=True),
            traj_in_image=dict(camera_traj=True, traj_glimpses=True),
        )
        return cls(**{**switches[variant], **overrides})


@dataclass
class TrainConfig:
    """How to train: optimisation, early stopping, seeds, where to write."""

    data: str
    out: str
    # More datasets whose train and val splits join the primary's (e.g. a policy's own rollouts);
    # test metrics stay on the primary's test split, each extra test split is reported beside it.
    extra_data: tuple[str, ...] = ()
    extra_repeat: int = 1  # each extra train split counted this many times per epoch (a small set weighs more)
    # Add to the training split one negative per success: its frame and trajectory under an
    # instruction naming another object or destination (tmsp_gym.counterfactual; needs the sidecar).
    counterfactual: bool = False
    variant: str = "full"
    seed: int = 0
    epochs: int = 40
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 0.01
    patience: int = 6  # epochs without validation improvement before stopping
    # What picks the best epoch (and stops early): validation "loss", or "auroc", which a shifted
    # class balance (counterfactual negatives move the logits, not the ranking) leaves alone.
    select_by: str = "loss"
    num_threads: int = 2
    progress: bool = True
    # Continue from out/last (saved every epoch) when it is there. A resumed run may change only
    # out, progress, num_threads and resume; any other difference is a ValueError naming the fields.
    resume: bool = True
    # Start from this checkpoint's weights and trajectory normalisation instead of a fresh model
    # (fine-tuning); ``model`` must equal the checkpoint's model config.
    init_from: str | None = None
    model: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self) -> None:
        if isinstance(self.model, dict):
            self.model = ModelConfig(**self.model)
        self.extra_data = tuple(self.extra_data)
        if self.extra_repeat < 1:
            raise ValueError(f"extra_repeat must be >= 1, got {self.extra_repeat}")
        if self.data in self.extra_data:
            raise ValueError(f"extra_data repeats the primary dataset {self.data!r}: {self.extra_data}")
        if self.select_by not in ("loss", "auroc"):
            raise ValueError(f"select_by must be 'loss' or 'auroc', got {self.select_by!r}")
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.patience < 1:
            raise ValueError(
                f"epochs, batch_size, patience must be >= 1 and lr > 0; got {self.epochs}, "
                f"{self.batch_size}, {self.patience}, {self.lr}"
            )


def config_to_dict(cfg) -> dict[str, Any]:
    """A plain dict of a config dataclass (for JSON metadata)."""
    return asdict(cfg)


def model_config_from_dict(d: dict[str, Any]) -> ModelConfig:
    """Rebuild a ``ModelConfig``; unknown keys raise rather than being dropped."""
    known = {f.name for f in fields(ModelConfig)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown model config keys {sorted(unknown)} (a newer checkpoint?)")
    return ModelConfig(**d)
