"""Split folders of episodes into chunk folders of at most ``--max-mb`` each, for the GPU machine.

One device call carries at most 64 MiB, the working tree included (with the committed model
pack, about 42 MB), so a training set of thousands of episodes goes over in several calls made
one after the other while the machine is warm: chunk ``k1`` with the call that starts the job,
``k2``, ``k3``, ... each with a short call of its own, which copies it into ``/tmp`` for the job's
``MORE_DATA``. The chunks hold hard links (no copy); an episode's name in a chunk is the
``--prefix`` of its source folder plus its own name, so episodes of several collections (which
all count from ``ep_000000``) do not collide. Only complete episodes go in, as the training
loader counts them (:func:`dreamitate_jax.data.episode.list_episodes`: no interrupted
``*.tmp-*`` writes, no folder missing a video or the rig).

    python experiments/chunk_episodes.py data/push_ov_192 data/push_s2_192 --prefix "" s2_ \\
        --out data --max-mb 24.0

prints one line per chunk (folder, episodes, bytes). ``--out`` must not hold ``k*`` folders
already (each run writes a fresh set).

On the device, the job joins the chunks that have landed into its training folder:

    python experiments/chunk_episodes.py --join /tmp/jobdata/k2 /tmp/jobdata/k3 --out /tmp/jobdata/k1

links every complete episode of each chunk into ``--out`` as ``<chunk>_<episode>`` (symbolic
links to the episode folders; a rerun skips the links that are there already) and prints the
training folder's episode count after each chunk.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dreamitate_jax.data.episode import list_episodes  # noqa: E402

DIR_OVERHEAD = 4096  # what a folder entry costs in a transfer's accounting, roughly


def episode_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.iterdir() if f.is_file())


def plan_chunks(items: list[tuple[Path, str, int]], max_bytes: int) -> list[list[tuple[Path, str, int]]]:
    """Greedy, in order: a new chunk starts when the next episode would pass ``max_bytes``."""
    chunks: list[list[tuple[Path, str, int]]] = []
    size = 0
    for it in items:
        cost = it[2] + DIR_OVERHEAD
        if cost > max_bytes:
            raise ValueError(f"{it[0]}: one episode ({cost} bytes) is larger than a chunk ({max_bytes})")
        if not chunks or size + cost > max_bytes:
            chunks.append([])
            size = 0
        chunks[-1].append(it)
        size += cost
    return chunks


def complete_episodes(folder: Path) -> list[Path]:
    """The finished episode folders of ``folder``, sorted (the loader's listing, unvalidated)."""
    return list_episodes(folder, validate=False).complete


def join(chunks: list[Path], dst: Path) -> list[tuple[Path, int]]:
    """Link every complete episode of each chunk into ``dst`` as ``<chunk name>_<episode name>``.

    Whatever an episode is named in its chunk (``ep_*``, ``s2_ep_*``, ...) it is linked: the
    session-37 job's shell glob took only ``ep_*`` and trained on 900 of 5,400 episodes. A link
    that exists already and points at the same folder is kept; one that points elsewhere is an
    error. Returns, per chunk, the number of complete episodes in ``dst`` after it.
    """
    if not dst.is_dir():
        raise SystemExit(f"{dst}: not a folder")
    counts = []
    for c in chunks:
        if not c.is_dir():
            raise SystemExit(f"{c}: not a folder")
        for e in complete_episodes(c):
            link = dst / f"{c.name}_{e.name}"
            target = e.resolve()
            if link.is_symlink() or link.exists():
                if link.resolve() != target:
                    raise SystemExit(f"{link}: exists and is not a link to {target}")
                continue
            link.symlink_to(target, target_is_directory=True)
        counts.append((c, len(complete_episodes(dst))))
    return counts


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("src", nargs="+", help="episode folders (each holding ep_* folders)")
    p.add_argument("--prefix", nargs="*", default=None,
                   help="one name prefix per source (default: none for the first, s<i>_ for the others)")
    p.add_argument("--out", required=True, help="where the chunk folders k1, k2, ... go")
    p.add_argument("--max-mb", type=float, default=24.0, help="chunk size limit in MB (10^6 bytes); with the ~42-MB tree, a call carries ~25 MB more")
    p.add_argument("--join", action="store_true",
                   help="the sources are chunks: link their episodes into --out (the training folder)")
    a = p.parse_args(argv)
    if a.join:
        for c, n in join([Path(s) for s in a.src], Path(a.out)):
            print(f"training episodes with {c}: {n}")
        return 0
    prefixes = a.prefix if a.prefix is not None else [""] + [f"s{i}_" for i in range(1, len(a.src))]
    if len(prefixes) != len(a.src):
        raise SystemExit(f"--prefix: {len(prefixes)} given for {len(a.src)} sources")
    items: list[tuple[Path, str, int]] = []
    seen: set[str] = set()
    for src, pre in zip(a.src, prefixes):
        d = Path(src)
        if not d.is_dir():
            raise SystemExit(f"{src}: not a folder")
        for e in complete_episodes(d):  # not those a collection is still writing
            name = pre + e.name
            if name in seen:
                raise SystemExit(f"{name}: two sources give this name; pass distinct --prefix values")
            seen.add(name)
            items.append((e, name, episode_bytes(e)))
    if not items:
        raise SystemExit("no complete episodes in the sources")
    out = Path(a.out)
    stale = sorted(out.glob("k[0-9]*")) if out.is_dir() else []
    if stale:
        raise SystemExit(f"{out}: holds chunk folders already ({', '.join(s.name for s in stale[:3])}); remove them first")
    try:
        chunks = plan_chunks(items, int(a.max_mb * 1e6))
    except ValueError as e:
        raise SystemExit(str(e))
    for k, chunk in enumerate(chunks, 1):
        cdir = out / f"k{k}"
        for src, name, _ in chunk:
            dst = cdir / name
            dst.mkdir(parents=True)
            for f in src.iterdir():
                if f.is_file():
                    os.link(f, dst / f.name)
        print(f"{cdir} {len(chunk)} {sum(c[2] + DIR_OVERHEAD for c in chunk)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
