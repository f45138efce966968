# eval_glossy_sun.yaml with an untextured albedo (synthetic.texture_contrast 0): each material one
# colour, as the paper's model of a few materials blended per vertex assumes. Separates the
# error the texture adds (a sample averages it over its footprint) from the inverse renderer's own.
description: Accuracy scene, three materials (diffuse, glossy, specular), a sun and sky per photo, untextured albedo.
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
  texture_contrast: 0.0
  envmaps: []
  seed: 3
