"""Policies: observe a stereo pair, return an action plan (:mod:`.dreamitate`)."""

from .dreamitate import (  # noqa: F401
    ActionPlan,
    DreamitatePolicy,
    PlanCheck,
    PolicyConfig,
    StereoObs,
    camera_to_world,
    default_track_config,
    tool_rgb,
    check_plan,
    fill_invalid,
    make_generate_fn,
    make_track_fn,
    symmetry_rotations,
    unpack_stereo,
    unwrap_symmetry,
)
