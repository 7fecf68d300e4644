"""The simulated world (MuJoCo / MJX): arms holding tools, the task scenes, IK, vectorised
execution, rendering of the rig cameras.  See issue P2 and DESIGN.md section 5."""
