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


@pytest.mark.slow
def test_vae_init_seeds_a_new_run_with_a_packs_weights(tmp_path, tsp, capsys):
    """``--vae-init PACK`` (a VAE whose checkpoint is gone): a run with no step to take saves the
    pack's weights unchanged; a step moves them; the steps behind them are reported, also when
    the new run resumes its own checkpoint; another model's VAE is refused."""
    import numpy as np

    from dreamitate_jax.video import modelpack as MP

    data = make_episodes(tmp_path / "data", n=2, w=32, h=18, frames=14)
    base = ["--data", str(data), "--config", "tiny", "--width", "32", "--height", "16", "--stage", "vae",
            "--vae-batch", "1", "--vae-frames", "2", "--workers", "1", "--log-every", "1", "--no-progress"]
    first = tmp_path / "first"
    assert tsp.main(base + ["--out", str(first), "--vae-steps", "2"]) == 0
    _, p_first, _ = MP.load_pack(first / "vae")

    same = tmp_path / "same"  # no time for a step: the pack's weights as they were
    assert tsp.main(base + ["--out", str(same), "--vae-init", str(first / "vae"), "--vae-seconds", "0"]) == 0
    assert "VAE: starting from" in capsys.readouterr().out
    _, p_same, info = MP.load_pack(same / "vae")
    flat = lambda p: {k: np.asarray(v) for k, v in MP.flatten_params(p["vae"]).items()}
    a, b = flat(p_first), flat(p_same)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert info["vae_init_steps"] == 2 and info["vae_total_steps"] == 2

    more = tmp_path / "more"
    # two steps: the fresh optimiser's warm-up gives the first a learning rate of 0
    assert tsp.main(base + ["--out", str(more), "--vae-init", str(first / "vae"), "--vae-steps", "2"]) == 0
    _, p_more, info = MP.load_pack(more / "vae")
    c = flat(p_more)
    assert any(not np.array_equal(a[k], c[k]) for k in a)
    assert info["vae_steps"] == 2 and info["vae_total_steps"] == 4
    capsys.readouterr()
    # the new run's own checkpoint is continued, --vae-init or not, and still counts the pack's steps
    assert tsp.main(base + ["--out", str(more), "--vae-init", str(first / "vae"), "--vae-steps", "3"]) == 0
    assert "--vae-init ignored" in capsys.readouterr().out
    info = MP.load_pack(more / "vae")[2]
    assert info["vae_steps"] == 3 and info["vae_total_steps"] == 5

    # seeding chains: a pack that was itself seeded passes on its total
    chain = tmp_path / "chain"
    assert tsp.main(base + ["--out", str(chain), "--vae-init", str(more / "vae"), "--vae-steps", "1"]) == 0
    info = MP.load_pack(chain / "vae")[2]
    assert info["vae_init_steps"] == 5 and info["vae_total_steps"] == 6
    # a run from scratch in a folder that once was seeded reports no steps behind it
    shutil.rmtree(chain / "vae_ckpt")
    shutil.rmtree(chain / "vae")
    assert tsp.main(base + ["--out", str(chain), "--vae-steps", "1"]) == 0
    info = MP.load_pack(chain / "vae")[2]
    assert info["vae_init_steps"] == 0 and info["vae_total_steps"] == 1

    with pytest.raises(ValueError, match="not the --config"):
        tsp.main(base + ["--out", str(tmp_path / "other"), "--vae-init", str(first / "vae"), "--config", "micro"])
