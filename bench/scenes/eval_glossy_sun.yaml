# Accuracy scene (bench/inverse_accuracy.py): a procedural object with a diffuse, a glossy
# (N = 50) and a specular (N = 500) material, 24 photos
# each under a sky with one sun (relight.synthetic.sky_envmap, a different sun direction per
# photo: one clear dominant light, for the light-direction measure), 4 held-out photos from other
# viewpoints under other suns. Linear EXR photos.
description: Accuracy scene, three materials (diffuse, glossy, specular), a sun and sky per photo.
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
  seed: 3
