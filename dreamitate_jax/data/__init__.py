"""Demonstration data: validated episode folders, video IO, the paper's clip pipeline and a
deterministic prefetching loader (see each module's docstring)."""

from .clips import (
    N_FRAMES, N_VIEW_FRAMES, PAPER_RESOLUTION, TASK_PRESETS, Clip, ClipSpec, clip_from_episode,
    clip_intrinsics, crop_resize_frames, expand_cond, pack_clip, packing_layout,
    subsample_indices, task_spec,
)
from .episode import (
    FORMAT_VERSION, Episode, EpisodeInfo, EpisodeWriter, EpisodeListing, EpisodeMeta, ToolPoses, list_episodes,
    make_tool_poses, open_episode, read_episode, read_episode_frames, remove_stale_tmp,
    write_episode,
)
from .loader import Batch, ClipLoader, batch_positions, collate, shard_batch
from .video_io import Mp4Writer, VideoInfo, probe_video, read_video, write_video
