# The Statue of Liberty photo collection (135 Internet photos with masks; see README "Data").
# Paths are relative to this file: put (or link) the photos in data/liberty/ at the repository
# root. Geometry comes from SfM/MVS on the photos (stages still to come).
description: Statue of Liberty, Internet photo collection.
photos: ../../data/liberty/images
masks: ../../data/liberty/masks
encoding: srgb
geometry:
  source: reconstruct
