"""CDR: conditional deterministic diffusion refinement (DDIM scheduler + conditional denoiser)."""

from .ddim import DDIMScheduler
from .denoiser import ConditionalDenoiser, UNetDenoiser, build_denoiser

__all__ = ["ConditionalDenoiser", "DDIMScheduler", "UNetDenoiser", "build_denoiser"]
