# The demo: a procedural object with three materials (diffuse, glossy N=50, specular N=500),
# 12 photos of 256 px, each under a sky with a sun from its own direction, rendered by Mitsuba 3
# with ground truth. Self-contained: needs no downloaded data.
description: Synthetic demo scene (procedural mesh, sky-and-sun lighting), rendered by Mitsuba 3.
synthetic:
  mesh: procedural
  subdivisions: 5
  n_photos: 12
  width: 256
  height: 256
  spp: 64
  format: png
  seed: 0
