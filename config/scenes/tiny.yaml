# The CI scene: the smallest that exercises every stage (about 12 photos at 256 px, 8-bit sRGB
# with clipping so overexposure masks are exercised).
description: Tiny synthetic scene for CI.
synthetic:
  mesh: procedural
  subdivisions: 4
  n_photos: 12
  width: 256
  height: 256
  spp: 32
  format: png
  clip_fraction: 0.02
  seed: 1
