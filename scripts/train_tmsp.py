"""Train the TMSP predictor (or a baseline variant) on a collected dataset.

    python scripts/train_tmsp.py --data data/paper --out runs/full-s0 --variant full --seed 0

Frozen features are extracted once into DATA/features/; later runs reuse them. Each epoch saves
OUT/last; run the same command again after a kill and training continues where it stopped.
Data-parallel on N processes (gloo on CPU, nccl on N GPUs); --batch-size is the global batch:

    torchrun --nproc_per_node 2 scripts/train_tmsp.py --data data/paper --out runs/full-s0
"""

from __future__ import annotations

import argparse
import json
import sys

from tmsp.cli import make_parser, run_main, setup_logging
from tmsp.config import VARIANTS, ModelConfig, TrainConfig
from tmsp.storage import write_json_atomic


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


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--data", required=True, help="dataset folder (manifest.json + shards)")
    p.add_argument("--extra-data", nargs="+", default=[], metavar="DIR",
                   help="more datasets whose train/val splits join --data's (e.g. a policy's rollouts)")
    p.add_argument("--extra-repeat", type=int, default=1, help="count each extra train split this many times per epoch")
    p.add_argument("--counterfactual", action="store_true",
                   help="add a counterfactual-instruction negative per training success "
                        "(needs scripts/counterfactual_instructions.py run on each dataset)")
    p.add_argument("--out", required=True, help="run folder: best/ checkpoint, log.csv, results.json")
    p.add_argument("--variant", choices=VARIANTS, default="full", help="model variant or baseline")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--epochs", type=int, default=40, help="maximum epochs")
    p.add_argument("--patience", type=int, default=6, help="early-stopping patience in epochs")
    p.add_argument("--select-by", choices=("loss", "auroc"), default="loss",
                   help="validation metric that picks the best epoch and stops early")
    p.add_argument("--batch-size", type=int, default=64, help="batch size (global under torchrun)")
    p.add_argument("--lr", type=float, default=3e-4, help="learning rate")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (per process under torchrun)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a ModelConfig field of the variant, e.g. --set dropout=0.2 (repeatable)")
    p.add_argument("--init-from", default=None, metavar="CHECKPOINT",
                   help="fine-tune: start from this checkpoint's weights; its model config and variant are used "
                        "(--variant and --set are refused with it)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-resume", action="store_true",
                   help="start over even if OUT/last holds the state of an interrupted run (without it, the run "
                        "resumes; it must have been started with the same options, --threads aside)")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    variant, model = model_for(p, a)
    cfg = TrainConfig(
        data=a.data, extra_data=tuple(a.extra_data), extra_repeat=a.extra_repeat, counterfactual=a.counterfactual,
        select_by=a.select_by, out=a.out, variant=variant, seed=a.seed, epochs=a.epochs,
        patience=a.patience, batch_size=a.batch_size, lr=a.lr, num_threads=a.threads, progress=not a.no_progress,
        resume=not a.no_resume, init_from=a.init_from, model=model,
    )
    from tmsp.distributed import context_from_env  # heavy (torch): after the arguments, so --help is quick
    from tmsp.train import train
    from tmsp_gym.provenance import provenance

    results = train(cfg)
    if not context_from_env().is_main:  # under torchrun, rank 0 alone writes and reports
        return 0
    results.update(provenance())
    write_json_atomic(f"{a.out}/results.json", results)
    t = results["test"]["overall"]
    print(f"{variant} seed {a.seed}: best epoch {results['best_epoch']}, test accuracy {t['accuracy']:.4f}, "
          f"AUROC {t['auroc']:.4f}, F1 {t['f1']:.4f}, ECE {t['ece']:.4f} (threshold {results['threshold']:.2f}); "
          f"checkpoint {results['checkpoint']}")
    return 0


def model_for(p: argparse.ArgumentParser, a: argparse.Namespace) -> tuple[str, ModelConfig]:
    """The variant and model config: the options', or with --init-from the checkpoint's."""
    if a.init_from is None:
        return a.variant, ModelConfig.for_variant(a.variant, **parse_overrides(a.set))
    if a.set or a.variant != p.get_default("variant"):
        p.error("--init-from takes the checkpoint's model config and variant; leave out --variant and --set")
    from tmsp.checkpoint import load_checkpoint  # heavy (torch): only with --init-from

    model, meta = load_checkpoint(a.init_from)  # checks the files, not only the config
    return meta.get("variant", "full"), model.cfg


if __name__ == "__main__":
    sys.exit(run_main(main))
