"""experiments/train_small_push.py's VAE stage across runs: a run that ends at its step budget
leaves a pack and a checkpoint; ``--stage vae`` with more steps continues that checkpoint and
rewrites the pack; without a checkpoint an existing pack is used as it is."""
import json
import shutil
import sys
from pathlib import Path

import pytest

from test_checkpoint import ROOT, make_episodes  # tests/video is on sys.path (rootdir conftest, prepend)


@pytest.fixture(scope="module")
def tsp():
    sys.path.insert(0, str(ROOT / "experiments"))
    try:
        import train_small_push
    finally:
        sys.path.pop(0)
    return train_small_push


@pytest.mark.slow
def test_vae_stage_continues_its_checkpoint_and_rewrites_the_pack(tmp_path, tsp, capsys):
    data = make_episodes(tmp_path / "data", n=2, w=32, h=18, frames=14)
    out = tmp_path / "run"
    base = ["--data", str(data), "--out", str(out), "--config", "tiny", "--width", "32", "--height", "16",
            "--stage", "vae", "--vae-batch", "1", "--vae-frames", "2", "--workers", "1", "--log-every", "1",
            "--no-progress"]
    info = lambda: json.loads((out / "vae" / "pipeline.json").read_text())["info"]

    assert tsp.main(base + ["--vae-steps", "2"]) == 0
    assert info()["vae_steps"] == 2 and sorted(p.name for p in (out / "vae_ckpt").iterdir() if p.name.isdigit()) == ["2"]
    first = capsys.readouterr().out
    assert "VAE: steps 0-2" in first and "resumed" not in first

    assert tsp.main(base + ["--vae-steps", "3"]) == 0
    second = capsys.readouterr().out
    assert "vae: resumed from" in second and "VAE: steps 2-3" in second, second
    assert info()["vae_steps"] == 3

    shutil.rmtree(out / "vae_ckpt")  # a pack without a checkpoint to continue: used as it is
    assert tsp.main(base + ["--vae-steps", "5"]) == 0
    assert "VAE: using" in capsys.readouterr().out and info()["vae_steps"] == 3
