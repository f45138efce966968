# Accuracy scene (bench/inverse_accuracy.py): a diffuse object with two materials, 24 photos
# under rotated light probes from
# ../shared/data/envmaps (a different probe and azimuth per photo), 4 held-out photos from
# other viewpoints under other lights. Linear EXR photos.
description: Accuracy scene, two diffuse materials, 1 % noise and 5 % outlier pixels.
synthetic:
  mesh: procedural
  subdivisions: 5
  n_photos: 24
  n_test_photos: 4
  width: 384
  height: 384
  spp: 128
  # held-out photos: the references of the relit PSNRs, 8 x the samples (docs/benchmarks.md)
  test_spp: 1024
  format: exr
  envmaps:
    - ../../../shared/data/envmaps/uffizi.hdr
    - ../../../shared/data/envmaps/grace.hdr
    - ../../../shared/data/envmaps/pisa.hdr
    - ../../../shared/data/envmaps/ennis.hdr
    - ../../../shared/data/envmaps/forest_slope_1k.hdr
    - ../../../shared/data/envmaps/potsdamer_platz_1k.hdr
    - ../../../shared/data/envmaps/studio_small_03_1k.hdr
    - ../../../shared/data/envmaps/venice_sunset_1k.hdr
  materials:
    - {colour: [0.70, 0.32, 0.20], lobes: [0.0, 0.0]}
    - {colour: [0.20, 0.45, 0.70], lobes: [0.0, 0.0]}
  noise: 0.01
  outlier_fraction: 0.05
  seed: 4
reflectance:
  n_materials: 2
