"""dreamitate-jax: Dreamitate (CoRL 2024) -- dream a stereo video of the task, track the tool, imitate it.

Stages (see DESIGN.md): ``geometry``/``camera``/``stereo`` (poses, the calibrated rig, the paper's
two-view fusion), ``data`` (episodes and the clip pipeline), ``video`` (SVD in Flax), ``tracking``
(render-and-compare tool tracking), ``sim`` (the MJX world), ``policy``.
"""
__version__ = "0.1.0"
