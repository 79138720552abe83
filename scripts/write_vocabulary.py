"""Record a checkpoint's training vocabulary, the words of this project's instructions, so the
predictor reads words outside it through the lexicon (``tmsp.vocabulary``).

    python scripts/write_vocabulary.py --checkpoint tmsp/checkpoints/tmsp-default
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tmsp.vocabulary import write_vocabulary
from tmsp_gym.instructions import instruction_vocabulary


def main(argv: list[str] | None = None) -> None:
    """Write CHECKPOINT/vocabulary.json."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="checkpoint or ensemble folder")
    args = parser.parse_args(argv)
    folder = Path(args.checkpoint)
    if not folder.is_dir():
        parser.error(f"--checkpoint {folder} is not a folder")
    path = write_vocabulary(folder, instruction_vocabulary())
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
