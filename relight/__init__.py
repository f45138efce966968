"""relight: relightable 3D models from photo collections (Haber et al., CVPR 2009).

The package holds the numerical kernels and the I/O at the edges; the Snakemake workflow in
``workflow/`` only wires them together.
"""

__version__ = "0.1.0"
