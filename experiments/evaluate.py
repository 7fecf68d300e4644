"""Closed-loop evaluation of the Dreamitate policy in simulation: the script form of
``dreamitate evaluate`` (see :mod:`dreamitate_jax.evaluate` for the flags and the outputs).

The paper's push-shape evaluation (32 held-out scenes, best of 4 rollouts)::

    python experiments/evaluate.py --task push_shape --policy dreamitate --split test --trials 32 \\
        --samples 4 --chunks 2 --checkpoint assets/checkpoints/push_shape_small --out out/eval_push
"""
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "osmesa")

from dreamitate_jax.evaluate import main  # noqa: E402

if __name__ == "__main__":
    try:
        sys.exit(main())
    except ValueError as e:
        print(f"evaluate: error: {e}", file=sys.stderr)
        sys.exit(2)
