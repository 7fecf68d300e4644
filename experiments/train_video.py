"""Train the stereo video model: the script form of ``dreamitate train-video``.

See :mod:`dreamitate_jax.video.train_cli` for the flags, the run folder and the presets.
"""
import sys

from dreamitate_jax.video.train_cli import CONFIGS, DEFAULT_SIZE, build_parser, main, model_config  # noqa: F401

if __name__ == "__main__":
    sys.exit(main())
