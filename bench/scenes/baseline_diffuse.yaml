# Baseline scene (bench/mitsuba_baseline.py): our inverse renderer against a plain Mitsuba 3
# differentiable-rendering script on the same photos. A diffuse object with two materials
# (procedural mesh, 2562 vertices), 12 linear EXR photos of 256 px, each under its own rotated
# light probe from ../shared/data/envmaps, 4 held-out photos from other viewpoints under other
# lights. Small, so that both methods converge in minutes on two cores.
description: Baseline scene, two diffuse materials, light probes, 2562 vertices.
synthetic:
  mesh: procedural
  subdivisions: 4
  n_photos: 12
  n_test_photos: 4
  width: 256
  height: 256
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
