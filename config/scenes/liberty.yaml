# The Statue of Liberty photo collection: 135 Internet photos (800x1200 JPEG) with masks of the
# statue and pedestal; sources and licences in SOURCES.md beside the data. Paths are relative to
# this file and point at the shared data folder next to the repository (<repo>/../shared/data,
# where CI clones it); link or copy the photos elsewhere and change the two paths to move it.
# Geometry comes from the photos: sfm (SIFT in the masks, retrieval matching, incremental
# mapping, upright alignment) -> mvs (dense matching on the best-registered photos, fusion,
# Poisson) -> mesh (crop, clean, simplify to 100K vertices). Only the photos that SfM
# registers get samples, lighting and re-renders (docs/benchmarks.md has the figures).
description: Statue of Liberty, Internet photo collection.
photos: ../../../shared/data/liberty/images
masks: ../../../shared/data/liberty/masks
encoding: srgb
geometry:
  source: reconstruct
