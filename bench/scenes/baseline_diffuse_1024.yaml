# The baseline scene of bench/mitsuba_baseline.py (baseline_diffuse.yaml) with photos of 1024 px
# instead of 256: the same object, materials, cameras, lights and seed. The baseline's cost grows
# with the pixels it renders, ours with the vertices it samples; this scene measures the ratio
# at a larger photo size.
description: Baseline scene at 1024 px, two diffuse materials, light probes, 2562 vertices.
synthetic:
  mesh: procedural
  subdivisions: 4
  n_photos: 12
  n_test_photos: 4
  width: 1024
  height: 1024
  spp: 128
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
  seed: 4
# Our model is diffuse too, as the baseline's is: Lambert only, so visibility.resolution auto
# gives n = 16 and the transport has one lobe.
reflectance:
  n_materials: 2
  basis: phong
  exponents: []
