"""Record a checkpoint's training vocabulary, the words of this project's instructions, so the
predictor reads words outside it through the lexicon (``tmsp.vocabulary``).

    python scripts/write_vocabulary.py --checkpoint tmsp/checkpoints/tmsp-default
"""

from __future__ import annotations

import sys
from pathlib import Path

from tmsp.cli import make_parser, run_main, setup_logging


def main(argv=None) -> int:
    p = make_parser(__doc__)
    p.add_argument("--checkpoint", required=True, help="checkpoint or ensemble folder")
    a = p.parse_args(argv)
    setup_logging(a.verbose)
    folder = Path(a.checkpoint)
    if not folder.is_dir():
        p.error(f"--checkpoint {folder} is not a folder")
    from tmsp.vocabulary import write_vocabulary
    from tmsp_gym.instructions import instruction_vocabulary

    words = instruction_vocabulary()
    print(f"wrote {write_vocabulary(folder, words)}: {len(words)} words")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(main))
