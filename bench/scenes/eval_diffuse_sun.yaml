# Accuracy scene (bench/inverse_accuracy.py): a diffuse object with two materials, 24 photos
# each under a sky with one sun (relight.synthetic.sky_envmap, a different sun direction per
# photo: one clear dominant light, for the light-direction measure), 4 held-out photos from other
# viewpoints under other suns. Linear EXR photos.
description: Accuracy scene, two diffuse materials, a sun and sky per photo.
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
  envmaps: []
  materials:
    - {colour: [0.70, 0.32, 0.20], lobes: [0.0, 0.0]}
    - {colour: [0.20, 0.45, 0.70], lobes: [0.0, 0.0]}
  seed: 4
reflectance:
  n_materials: 2
