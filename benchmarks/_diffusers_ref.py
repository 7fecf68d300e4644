"""The PyTorch references of the benchmarks: diffusers / transformers modules built from our
configs with their own random initialisation (no download), and SVD's Euler scheduler."""
from __future__ import annotations


def diffusers_modules(unet_cfg, vae_cfg, clip_cfg, clip_image_size: int | None = None):
    """``(UNetSpatioTemporalConditionModel, AutoencoderKLTemporalDecoder,
    CLIPVisionModelWithProjection)`` with the shapes of our ``UNetConfig`` / ``VAEConfig`` /
    ``CLIPVisionConfig`` (``clip_image_size`` overrides the tower's input size: diffusers' SVD
    pipeline always resizes to 224). Built on torch's current default device."""
    import diffusers
    import transformers

    unet = diffusers.UNetSpatioTemporalConditionModel(**unet_cfg.to_diffusers_config())
    vae = diffusers.AutoencoderKLTemporalDecoder(
        in_channels=3, out_channels=3, block_out_channels=tuple(vae_cfg.block_out_channels),
        layers_per_block=vae_cfg.layers_per_block, latent_channels=vae_cfg.latent_channels,
        down_block_types=("DownEncoderBlock2D",) * len(vae_cfg.block_out_channels))
    e = clip_cfg
    clip = transformers.CLIPVisionModelWithProjection(transformers.CLIPVisionConfig(
        hidden_size=e.hidden_size, intermediate_size=e.intermediate_size, num_hidden_layers=e.num_hidden_layers,
        num_attention_heads=e.num_attention_heads, image_size=clip_image_size or e.image_size,
        patch_size=e.patch_size, projection_dim=e.projection_dim, hidden_act=e.hidden_act))
    return unet, vae, clip


def svd_scheduler():
    """diffusers' ``EulerDiscreteScheduler`` as SVD's scheduler config sets it up (v-prediction,
    Karras sigmas 0.002..700; ``video/sampler.py`` is our side of it)."""
    import diffusers

    return diffusers.EulerDiscreteScheduler(
        num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
        prediction_type="v_prediction", interpolation_type="linear", use_karras_sigmas=True,
        sigma_min=0.002, sigma_max=700.0, timestep_spacing="leading", timestep_type="continuous", steps_offset=1)
