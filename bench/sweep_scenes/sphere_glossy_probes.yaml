# Time-versus-error sweep scene (bench/sweep.py): the procedural displaced sphere (2562 vertices,
# subdivisions 4); three materials with a Phong 50 lobe; light: a different probe per photo (probe
# k mod 8, random azimuth). 12 fitted photos of 256 x 256 at 64 spp (linear EXR) and 4 held-out
# photos from other viewpoints under other lights.
description: Sweep scene, sphere, glossy, a light per photo.
synthetic:
  mesh: procedural
  subdivisions: 4
  n_photos: 12
  n_test_photos: 4
  width: 256
  height: 256
  spp: 64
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
    - {colour: [0.70, 0.32, 0.20], lobes: [0.25, 0.0]}
    - {colour: [0.20, 0.45, 0.70], lobes: [0.15, 0.0]}
    - {colour: [0.75, 0.72, 0.50], lobes: [0.30, 0.0]}
  seed: 6
