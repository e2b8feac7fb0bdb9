"""CDR: conditional deterministic diffusion refinement (DDIM scheduler + conditional denoiser)."""

from .ddim import DDIMScheduler
from .denoiser import ConditionalDenoiser

__all__ = ["ConditionalDenoiser", "DDIMScheduler"]
