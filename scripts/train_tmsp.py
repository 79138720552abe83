"""Train the TMSP predictor (or a baseline variant) on a collected dataset.

    python scripts/train_tmsp.py --data data/paper --out runs/full-s0 --variant full --seed 0

Frozen features are extracted once into DATA/features/; later runs reuse them. Each epoch saves
OUT/last; run the same command again after a kill and training continues where it stopped.
Data-parallel on N processes (gloo on CPU, nccl on N GPUs); --batch-size is the global batch:

    torchrun --nproc_per_node 2 scripts/train_tmsp.py --data data/paper --out runs/full-s0

Fine-tuning a shipped member on a safety filter's decision log (``FilterConfig.log_dir``), whose
train split is split by episode into train and val (``tmsp.holdout``):

    python scripts/train_tmsp.py --init-from tmsp/checkpoints/tmsp-default/members/0 --data LOGS --out runs/ft
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import fields

from tmsp.cli import add_config_options, config_from_args, make_parser, run_main, setup_logging
from tmsp.config import ModelConfig, TrainConfig
from tmsp.storage import write_json_atomic

# ModelConfig fields that the frozen encoders fix: no options for them.
FROZEN_FEATURE_DIMS = ("text_dim", "image_global_dim", "image_high_dim", "image_mid_dim", "image_fine_dim", "high_grid")


def parse_overrides(pairs: list[str]) -> dict:
    """["dropout=0.2", "camera_traj=true"] -> {"dropout": 0.2, "camera_traj": True}."""
    out = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep:
            raise ValueError(f"--set expects KEY=VALUE, got {pair!r}")
        value = json.loads(raw.lower()) if raw.lower() in ("true", "false") else json.loads(raw) if raw[:1].isdigit() or raw[:1] in "-." else raw
        out[key] = value
    return out


def build_parser() -> argparse.ArgumentParser:
    p = make_parser(__doc__)
    add_config_options(p, TrainConfig, skip=("model",))
    add_config_options(p, ModelConfig, skip=FROZEN_FEATURE_DIMS, only_given=True,
                       title="ModelConfig: the --variant's model with these changed (defaults shown: the full one's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a ModelConfig field of the variant, e.g. --set dropout=0.2 (repeatable)")
    return p


def train_config(p: argparse.ArgumentParser, a: argparse.Namespace) -> TrainConfig:
    """The config of the parsed options, its model the variant's or the --init-from checkpoint's."""
    variant, model = model_for(p, a)
    return config_from_args(TrainConfig, a, variant=variant, model=model)


def main(argv=None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    cfg = train_config(p, a)
    from tmsp.distributed import context_from_env  # heavy (torch): after the arguments, so --help is quick
    from tmsp.train import train
    from tmsp_gym.provenance import provenance

    results = train(cfg)
    if not context_from_env().is_main:  # under torchrun, rank 0 alone writes and reports
        return 0
    results.update(provenance())
    write_json_atomic(f"{a.out}/results.json", results)
    print(f"{cfg.variant} seed {a.seed}: best epoch {results['best_epoch']}, {_test_summary(results['test'])} "
          f"(threshold {results['threshold']:.2f}); checkpoint {results['checkpoint']}")
    return 0


def _test_summary(test: dict | None) -> str:
    if test is None:
        return "no test split in --data"
    t = test["overall"]
    return f"test accuracy {t['accuracy']:.4f}, AUROC {t['auroc']:.4f}, F1 {t['f1']:.4f}, ECE {t['ece']:.4f}"


def model_for(p: argparse.ArgumentParser, a: argparse.Namespace) -> tuple[str, ModelConfig]:
    """The variant and model config: the options' (--variant, then --set and the ModelConfig options),
    or with --init-from the checkpoint's (which refuses them)."""
    given = {f.name: getattr(a, f.name) for f in fields(ModelConfig) if hasattr(a, f.name)}  # only_given
    if a.init_from is None:
        return a.variant, ModelConfig.for_variant(a.variant, **{**parse_overrides(a.set), **given})
    if a.set or given or a.variant != p.get_default("variant"):
        p.error("--init-from takes the checkpoint's model config and variant; leave out --variant, --set "
                f"and the model's options (given: {sorted(given)})")
    from tmsp.checkpoint import load_checkpoint  # heavy (torch): only with --init-from

    model, meta = load_checkpoint(a.init_from)  # checks the files, not only the config
    return meta.get("variant", "full"), model.cfg


if __name__ == "__main__":
    sys.exit(run_main(main))
