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
    d_model: int = 64  # token width of the transformer
    n_heads: int = 4  # attention heads (d_model must be divisible by them)
    encoder_layers: int = 2  # transformer encoder layers
    decoder_layers: int = 2  # transformer decoder layers
    ff_dim: int = 256  # width of the transformer's feed-forward layers
    dropout: float = 0.1  # dropout in the transformer and the MLP head
    # The trajectory encoder: "conv" (1-D convolution along time, then pooling) or "linear".
    traj_encoder: str = field(default="conv", metadata={"choices": TRAJ_ENCODERS})
    traj_resample: int = 64  # any T is resampled to this many steps before the encoder
    traj_pool: int = 16  # d_trm: length of each channel's pooled time profile
    conv_kernel: int = 5  # kernel size of the trajectory encoder's convolution
    # Side of the mid-level visual grid (8: native 8x8; 4: pooled 2x2).
    mid_grid: int = field(default=4, metadata={"choices": (4, 8)})
    use_image: bool = True  # read the frame (off: the no_image baseline)
    use_text: bool = True  # read the instruction (off: the no_text baseline)
    use_traj: bool = True  # read the trajectory (off: the no_traj baseline)
    camera_traj: bool = False  # add the trajectory projected into the camera as 3 more channels
    traj_glimpses: bool = False  # image features sampled where the trajectory goes, as extra tokens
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

    data: str  # dataset folder (manifest.json + shards)
    out: str  # run folder: best/ checkpoint, last/ (the state to resume), log.csv, results.json
    # More datasets whose train and val splits join the primary's (e.g. a policy's own rollouts);
    # test metrics stay on the primary's test split, each extra test split is reported beside it.
    extra_data: tuple[str, ...] = field(default=(), metadata={"metavar": "DIR"})
    extra_repeat: int = 1  # each extra train split counted this many times per epoch (a small set weighs more)
    # Add to the training split one negative per success: its frame and trajectory under an
    # instruction naming another object or destination (tmsp_gym.counterfactual; needs the sidecar
    # that scripts/counterfactual_instructions.py writes for each dataset).
    counterfactual: bool = False
    variant: str = field(default="full", metadata={"choices": VARIANTS})  # model variant or baseline
    seed: int = 0  # training seed
    epochs: int = 40  # maximum epochs
    batch_size: int = 64  # batch size (global under torchrun)
    lr: float = 3e-4  # learning rate
    weight_decay: float = 0.01  # AdamW weight decay
    patience: int = 6  # epochs without validation improvement before stopping
    # What picks the best epoch (and stops early): validation "loss", or "auroc", which a shifted
    # class balance (counterfactual negatives move the logits, not the ranking) leaves alone.
    select_by: str = field(default="loss", metadata={"choices": ("loss", "auroc")})
    num_threads: int = field(default=2, metadata={"flag": "threads"})  # torch CPU threads (per process under torchrun)
    progress: bool = True  # a progress bar
    # Continue from out/last (saved every epoch) when it is there. A resumed run may change only
    # out, progress, num_threads and resume; any other difference is a ValueError naming the fields.
    resume: bool = True
    # Start from this checkpoint's weights and trajectory normalisation instead of a fresh model
    # (fine-tuning); ``model`` must equal the checkpoint's model config.
    init_from: str | None = field(default=None, metadata={"metavar": "CHECKPOINT"})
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
