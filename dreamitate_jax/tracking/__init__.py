"""Tool tracking by differentiable render-and-compare (pure JAX).

mesh    -- ``load_mesh`` (trimesh, units stated), validation, decimation, surface samples.
raster  -- the soft rasteriser (silhouette, depth, colour on a crop; chunked over pixel tiles).
detect  -- headless initialisation: background subtraction, skin removal, colour segmentation.
refine  -- per-view coarse initialisation (rotation hypotheses) + Levenberg-Marquardt.
track   -- ``track_stereo_video``: video tracking in both views, joint / midpoint stereo fusion.
metrics -- BOP pose errors (rotation, translation, ADD, ADD-S).
"""
from .mesh import Mesh, decimate, load_mesh, make_mesh, sample_surface
from .track import TrackConfig, TrackResult, track_stereo_video

__all__ = ["Mesh", "load_mesh", "make_mesh", "decimate", "sample_surface", "TrackConfig", "TrackResult",
           "track_stereo_video"]
