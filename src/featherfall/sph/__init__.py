"""Weakly compressible SPH for the air and rigid object clusters (paper section 5,
Appendix B, Eq. 9-12): kernels, neighbour search, sums and the frame predictor."""

from .forces import accelerations, density, pressure, xsph_correction
from .kernels import kernel, kernel_grad
from .model import SPHParams, Particles, make_gas_block, make_object_cluster
from .neighbours import neighbour_pairs
from .step import frame_step, mirror_ghosts, step

__all__ = [
    "SPHParams", "Particles", "make_gas_block", "make_object_cluster", "kernel", "kernel_grad",
    "neighbour_pairs", "density", "pressure", "accelerations", "xsph_correction", "step",
    "frame_step", "mirror_ghosts",
]
