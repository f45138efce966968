# Time-versus-error sweep scene (bench/sweep.py): the procedural displaced sphere (2562 vertices,
# subdivisions 4); the default three materials (Lambert, Phong 50, Phong 500); light: one probe
# (uffizi) at one azimuth for every photo. 12 fitted photos of 256 x 256 at 64 spp (linear EXR)
# and 4 held-out photos from other viewpoints under other lights.
description: Sweep scene, sphere, mixed, one light.
synthetic:
  mesh: procedural
  subdivisions: 4
  n_photos: 12
  n_test_photos: 4
  width: 256
  height: 256
  spp: 64
  format: exr
  same_light: true
  envmaps:
    - ../../../shared/data/envmaps/uffizi.hdr
  materials:
    - {colour: [0.70, 0.32, 0.20], lobes: [0.0, 0.0]}
    - {colour: [0.20, 0.45, 0.70], lobes: [0.25, 0.0]}
    - {colour: [0.75, 0.72, 0.50], lobes: [0.0, 0.15]}
  seed: 6
