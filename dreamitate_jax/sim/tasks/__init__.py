"""The paper's task scenes (Section 4, Appendix B-C).  Each module provides
``make_scene(key, split) -> Scene``, its metric and a scripted ``expert_trajectory``."""

from dreamitate_jax.sim.tasks import push_shape, rotation, scooping, sweeping

TASKS = {"push_shape": push_shape, "sweeping": sweeping, "scooping": scooping, "rotation": rotation}

__all__ = ["TASKS", "push_shape", "sweeping", "scooping", "rotation"]
