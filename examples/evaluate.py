"""Metrics table of a checkpoint (minADE / minFDE / MR / brier-minFDE at K = 1 and 6; ATE / CTE on the
highway) on a split, next to constant velocity.

    python examples/evaluate.py runs/gorela/checkpoints/last.ckpt
    python examples/evaluate.py CKPT --split test --num-scenes 500 --json results/test.json
    python examples/evaluate.py CKPT --dataset av2 --root /data/av2 --split val

Same as `gorela evaluate`.
"""

import sys

from pyg_gorela.cli import evaluate_main


def main(argv=None):
    return evaluate_main(argv)


if __name__ == "__main__":
    main(sys.argv[1:])
