"""Success rate of the human-like demonstrators (task metric) on N scenes per split.

    python experiments/demonstrator_success.py [--tasks push_shape sweeping] [--n 50]

Scenes are the collect command's first-attempt scenes: seed ``episode_seed(seed, i)`` for
``i < n`` (no retries, no rendering). Prints one row per (task, split) and a JSON summary.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from dreamitate_jax.collect import episode_seed
from dreamitate_jax.sim import demonstrator as dm


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", nargs="+", default=list(dm.DEMO_TASKS))
    p.add_argument("--n", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    summary = {}
    for task in a.tasks:
        for split in ("train", "test"):
            t0 = time.time()
            ok, errors, extra = 0, 0, []
            for i in range(a.n):
                s = episode_seed(a.seed, i)
                try:
                    r = dm.run_demonstration(task, s, split)
                except RuntimeError:
                    errors += 1
                    continue
                ok += r.success
                extra.append({k: v for k, v in r.metrics.items() if isinstance(v, float)})
            keys = extra[0].keys() if extra else []
            means = {k: float(np.mean([e[k] for e in extra])) for k in keys}
            row = dict(n=a.n, success=ok, rate=ok / a.n, no_plan=errors, seconds=round(time.time() - t0, 1), **means)
            if task == "push_shape" and extra:
                ious = np.array([e["iou"] for e in extra])
                rots = np.array([e["rot_err_deg"] for e in extra])
                for thr in (0.5, 0.7):
                    row[f"rate_iou>={thr}_rot<=10"] = float(np.sum((ious >= thr) & (rots <= 10)) / a.n)
            summary[f"{task}/{split}"] = row
            print(task, split, json.dumps(row), flush=True)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
