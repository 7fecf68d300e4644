"""experiments/chunk_episodes.py: chunks under the size limit, every complete episode once, no collisions."""
import importlib.util
from pathlib import Path

import pytest

from dreamitate_jax.data import episode as ep

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("chunk_episodes", ROOT / "experiments" / "chunk_episodes.py")
ce = importlib.util.module_from_spec(spec)
spec.loader.exec_module(ce)


def _episodes(root: Path, sizes, incomplete=(), interrupted=()):
    """Episode folders with the loader's required files; ``incomplete`` ones lack cam2.mp4 and
    ``interrupted`` ones carry every file but the ``*.tmp-*`` name of a write not yet renamed."""
    for i, n in enumerate(sizes):
        d = root / (f"ep_{i:06d}" + (f"{ep.TMP_MARK}abc" if i in interrupted else ""))
        d.mkdir(parents=True)
        (d / "cam1.mp4").write_bytes(b"x" * n)
        (d / "rig.json").write_text("{}")
        (d / "meta.json").write_text("{}")
        if i not in incomplete:
            (d / "cam2.mp4").write_bytes(b"y")


def test_chunks_respect_limit_and_hold_every_complete_episode(tmp_path, capsys):
    _episodes(tmp_path / "a", [3000, 5000, 2000, 7000], incomplete=(2,))
    _episodes(tmp_path / "b", [4000, 4000, 1000], interrupted=(2,))
    limit = 13000  # bytes; each episode also costs DIR_OVERHEAD
    rc = ce.main([str(tmp_path / "a"), str(tmp_path / "b"), "--prefix", "", "s2_",
                  "--out", str(tmp_path / "out"), "--max-mb", str(limit / 1e6)])
    assert rc == 0
    chunks = sorted((tmp_path / "out").glob("k*"))
    names = sorted(e.name for c in chunks for e in c.iterdir())
    # ep_000002 of "a" lacks a video and b's third is an interrupted write: both left out; "b"
    # episodes carry the prefix
    assert names == ["ep_000000", "ep_000001", "ep_000003", "s2_ep_000000", "s2_ep_000001"]
    for c in chunks:
        total = sum(ce.episode_bytes(e) + ce.DIR_OVERHEAD for e in c.iterdir())
        assert total <= limit
    # the folders follow the greedy plan of the same sizes, in order
    sizes = [ce.episode_bytes(e) for r in ("a", "b") for e in ce.complete_episodes(tmp_path / r)]
    assert [n // 1000 for n in sizes] == [3, 5, 7, 4, 4]
    plan = ce.plan_chunks([(Path("x"), "x", n) for n in sizes], limit)
    assert [len(c) for c in plan] == [len(list(c.iterdir())) for c in chunks]
    # hard links: same inode as the source
    src = tmp_path / "a" / "ep_000000" / "cam1.mp4"
    linked = next(p for p in (tmp_path / "out").glob("k*/ep_000000/cam1.mp4"))
    assert linked.stat().st_ino == src.stat().st_ino
    assert len(capsys.readouterr().out.strip().splitlines()) == len(chunks)


def test_refuses_collisions_stale_chunks_and_oversized_episodes(tmp_path):
    _episodes(tmp_path / "a", [100])
    _episodes(tmp_path / "b", [100])
    with pytest.raises(SystemExit, match="two sources give this name"):
        ce.main([str(tmp_path / "a"), str(tmp_path / "b"), "--prefix", "", "", "--out", str(tmp_path / "o")])
    (tmp_path / "o2" / "k1").mkdir(parents=True)
    with pytest.raises(SystemExit, match="chunk folders already"):
        ce.main([str(tmp_path / "a"), "--out", str(tmp_path / "o2")])
    with pytest.raises(SystemExit, match="larger than a chunk"):
        ce.main([str(tmp_path / "a"), "--out", str(tmp_path / "o3"), "--max-mb", "0.001"])
    assert not (tmp_path / "o3").exists() or not list((tmp_path / "o3").glob("k*"))


def test_join_links_every_chunked_episode_back_into_one_training_folder(tmp_path, capsys):
    # the chunks of several collections (names ep_*, s2_ep_*) joined into the first chunk, as the
    # device job does: every complete episode once, whatever its prefix
    _episodes(tmp_path / "a", [3000, 5000, 2000, 7000], incomplete=(2,))
    _episodes(tmp_path / "b", [4000, 4000, 4000])
    ce.main([str(tmp_path / "a"), str(tmp_path / "b"), "--prefix", "", "s2_",
             "--out", str(tmp_path / "out"), "--max-mb", str(12000 / 1e6)])
    capsys.readouterr()
    chunks = sorted((tmp_path / "out").glob("k*"), key=lambda c: int(c.name[1:]))
    assert len(chunks) >= 3
    train, rest = chunks[0], chunks[1:]
    assert ce.main(["--join", *map(str, rest), "--out", str(train)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == len(rest) and lines[-1].endswith(": 6")
    # the training folder reaches the same episode files as the sources (6 complete: 3 of a, 3 of b)
    srcs = {(e / "cam1.mp4").stat().st_ino for root in ("a", "b") for e in ce.complete_episodes(tmp_path / root)}
    joined = {(e / "cam1.mp4").stat().st_ino for e in ce.complete_episodes(train)}
    assert joined == srcs and len(ce.complete_episodes(train)) == len(srcs) == 6
    # a second join (a retried call) adds nothing and does not fail
    assert ce.main(["--join", *map(str, rest), "--out", str(train)]) == 0
    assert len(ce.complete_episodes(train)) == 6
    # a name that exists and is not that chunk's episode is refused
    other = tmp_path / "other" / "ep_000000"
    other.mkdir(parents=True)
    for f in ep.REQUIRED_FILES:
        (other / f).write_text("{}")
    clash = train / f"{rest[0].name}_{ce.complete_episodes(rest[0])[0].name}"
    clash.unlink()
    clash.symlink_to(other, target_is_directory=True)
    with pytest.raises(SystemExit, match="is not a link to"):
        ce.join(rest, train)
