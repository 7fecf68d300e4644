"""The video model: SVD's spatio-temporal UNet, VAE, image embedder, EDM and sampler.

Submodules are imported explicitly (``from dreamitate_jax.video import unet``) so that
importing this package stays cheap and never pulls in torch.
"""
