"""Words the predictor never saw: accuracy and AUROC of the same samples under their own instructions
and under instructions whose colour, shape, verb or place words are replaced by held-out lexicon words.

    python scripts/eval_vocabulary.py --data data/vocab_report --json docs/bench/vocabulary.json
    python scripts/eval_vocabulary.py --data data/vocab_report --test-words words.json --json OUT

Per word class: "as given" scores the reworded instructions with no vocabulary (what the model makes
of the new words), "read" with a vocabulary built from the other half of the lexicon only (so it
holds none of the test words either), "read_whole_lexicon" with the whole lexicon, as the shipped
predictor reads them (it holds the test words: a coverage figure, not a held-out one). With
--test-words the test words come from a list outside the lexicon, and "read" is the shipped reading
of them. Drops carry a 95 % paired bootstrap interval over scenes.
"""

from __future__ import annotations

import logging
import sys
from typing import Any

import numpy as np

from tmsp.cli import make_parser, prepare_outputs, run_main, setup_logging

ACCURACY_THRESHOLD = 0.5
BOOTSTRAP_SAMPLES = 1000
SETTINGS = ("as_given", "read", "read_whole_lexicon")


def _metrics(p: np.ndarray, y: np.ndarray) -> dict[str, float]:
    from tmsp.metrics import auroc

    return {"accuracy": float(np.mean((p >= ACCURACY_THRESHOLD) == y)), "auroc": auroc(p, y)}


def _drop(base: np.ndarray, new: np.ndarray, y: np.ndarray, scene: np.ndarray, key: str) -> dict[str, Any]:
    """base - new of metric ``key``, with a bootstrap interval resampling scenes."""
    from tmsp_gym.intervals import group_bootstrap_interval

    def stat(rows: np.ndarray) -> float | None:
        if len(set(y[rows].tolist())) < 2:
            return None
        return _metrics(base[rows], y[rows])[key] - _metrics(new[rows], y[rows])[key]

    point = stat(np.arange(len(y)))
    return {"drop": point, "ci95": group_bootstrap_interval(stat, scene, n_boot=BOOTSTRAP_SAMPLES)}


def class_report(result: dict[str, Any], cls: str) -> dict[str, Any]:
    """Metrics and drops of one word class's samples."""
    part = result[cls]
    rows = part["samples"]
    if not len(rows):  # no instruction of the data names a word of this class
        return {"n": 0, "scenes": 0}
    y, scene, base = result["labels"][rows], result["scene"][rows], result["in_vocabulary"][rows]
    report: dict[str, Any] = {"n": int(len(rows)), "scenes": int(len(np.unique(scene))),
                              "in_vocabulary": _metrics(base, y), "examples": part["instructions"][:5:]}
    for setting in (s for s in SETTINGS if s in part):
        report[setting] = {**_metrics(part[setting], y),
                           **{f"{k}_drop": _drop(base, part[setting], y, scene, k) for k in ("accuracy", "auroc")}}
    return report


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--split", default="test", choices=("train", "val", "test"), help="split")
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: the shipped one)")
    p.add_argument("--test-part", default="b", choices=("a", "b"), help="the lexicon half the test words come from")
    p.add_argument("--test-words", default=None, metavar="JSON",
                   help="a held-out word list {class: {concept: [phrases]}} outside the lexicon, read with the "
                        "whole lexicon (instead of --test-part)")
    p.add_argument("--seed", type=int, default=0, help="seed of the word draws")
    p.add_argument("--json", required=True, help="where to write the figures")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    from tmsp.data import TMSPDataset
    from tmsp.lexicon import CLASSES
    from tmsp.predictor import TMSPPredictor
    from tmsp.storage import write_json_atomic
    from tmsp.vocabulary_eval import heldout_scores, read_test_words
    from tmsp_gym.instructions import instruction_vocabulary
    from tmsp_gym.provenance import provenance

    prepare_outputs(a.json)
    # The test words are unreadable by design: the predictor's warning per instruction would flood the log.
    logging.getLogger("tmsp.predictor").setLevel(logging.ERROR)
    predictor = TMSPPredictor.from_pretrained(a.checkpoint)
    known = predictor.vocabulary.known_words if predictor.vocabulary else instruction_vocabulary()
    test_words = read_test_words(a.test_words, known) if a.test_words else None
    result = heldout_scores(predictor, TMSPDataset(a.data, a.split), known, test_part=a.test_part,
                            test_words=test_words, seed=a.seed)
    out: dict[str, Any] = {"data": a.data, "split": a.split, "checkpoint": a.checkpoint,
                           "test_part": None if test_words else a.test_part, "test_words": a.test_words,
                           "seed": a.seed, "accuracy_threshold": ACCURACY_THRESHOLD,
                           "all": {"n": int(len(result["labels"])), **_metrics(result["in_vocabulary"], result["labels"])},
                           "classes": {c: class_report(result, c) for c in CLASSES}, **provenance()}
    write_json_atomic(a.json, out)
    for c, r in out["classes"].items():
        if not r["n"]:
            print(f"  {c:<7} n=0    (no instruction names a word of this class)")
            continue
        line = f"  {c:<7} n={r['n']:<4} in-vocabulary {r['in_vocabulary']['accuracy']:.3f}/{r['in_vocabulary']['auroc']:.3f}"
        for s in (s for s in SETTINGS if s in r):
            line += (f"  {s} {r[s]['accuracy']:.3f}/{r[s]['auroc']:.3f} (drop {r[s]['accuracy_drop']['drop']:+.3f}, "
                     f"{r[s]['auroc_drop']['drop']:+.3f})")
        print(line)
    print(f"eval_vocabulary: all n={out['all']['n']} accuracy {out['all']['accuracy']:.3f} "
          f"AUROC {out['all']['auroc']:.3f} -> {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
