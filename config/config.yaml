# Defaults of the workflow; every key is documented in workflow/schemas/config.schema.yaml.
# Override any of them with `--config key=value` (nested: `--config linearise='{dilate_px: 3}'`
# replaces the whole block, so prefer a config file passed with --configfile).

# Scene to run: a name (config/scenes/NAME.yaml) or a path to a scene file.
scene: demo
# Output root: results land in RESULTS/SCENE/.
results: results
# An undecodable photo: skip (warn, list it in inventory.json) or fail.
on_unreadable_photo: skip

linearise:
  # Encoded level (0-1) at or above which a channel of an 8/16-bit photo is overexposed.
  overexposure_level: 0.98
  # Linear level masking saturated pixels of EXR/HDR photos (null: never).
  float_saturation: null
  # Dilation radius of the overexposure mask, pixels.
  dilate_px: 2

visibility:
  # Octahedral map side (n x n directions per vertex), or auto: from the sharpest lobe of the
  # scene's basis (Lambert only 16, Phong N = 50 32, N >= 200 64; relight/mapres.py), at most
  # max_resolution. A diffuse scene thus gets 16; the Phong 50 + 500 default basis 32.
  resolution: auto
  max_resolution: 32
  # Rays per texel side (1: one bit per texel; more: visible fraction).
  supersample: 1
  # Ray-origin offset along the normal, fraction of the bounding-box diagonal.
  offset: 1.0e-4

samples:
  # Views more grazing than this cosine to the normal get zero confidence.
  min_cos_view: 0.1
  # Offset of the camera-occlusion ray origin, fraction of the bounding-box diagonal.
  occlusion_offset: 1.0e-4
  # Radius of the filter footprint relative to the vertex's area as a disc in its tangent plane
  # (1: its whole area; 0.5: a quarter, which blurs material edges less; docs/benchmarks.md).
  footprint_scale: 0.5
  # Vertices projecting closer than this to the border get no sample (pixels).
  border_px: 2.0
  # Footprints less valid than this (overexposed, masked pixels) get zero confidence.
  min_valid_fraction: 0.98

transport:
  # Haar coefficients kept per transport row (K).
  keep: 128
  # direct (exact BRDF slices in the world frame) or rotation (Wang et al. 2006 tables).
  method: direct
  # Sub-texels per texel side for the BRDF slices.
  supersample: 2
  # Samples per batch.
  chunk: 4096

inverse:
  # Outer iterations (lighting, blending, materials, gauge) and the stopping rule: the fit
  # stops when the robust objective falls by less than tol in one iteration. max_iterations is
  # a cap; at 10 (before 2026-12-23) it stopped the Mitsuba scenes' fits while they still fell
  # by 0.4-1.3 % an iteration (docs/benchmarks.md, "Twelfth session").
  max_iterations: 30
  tol: 1.0e-3
  # Samples per photo in the lighting step per texel of the map (0: all); materials use all.
  lighting_rows_per_texel: 8
  # Rounds of blending + materials per lighting step.
  material_iterations: 4
  # L1 weight of the blending weights (relative). 0: none; even 1e-3 moved the albedo (the
  # Lambert weight) along directions the data barely constrain (docs/benchmarks.md).
  blend_l1: 0.0
  # Gauge: mean diffuse albedo of the observed vertices.
  reference_albedo: 0.5
  # Initial weight of the specular lobes relative to the diffuse albedo. With a list, the first
  # iteration runs from each and the lowest robust objective goes on (one iteration more per
  # extra value): started at 0.05, a diffuse object keeps spurious highlights; started at 0, a
  # glossy one settles slower (docs/benchmarks.md).
  specular_fraction: [0.0, 0.05]
  # Drop a specular basis BRDF whose share of the predicted radiance stays below this for two
  # iterations (logged; 0: keep all).
  drop_lobe_share: 1.0e-4
  # In each material round after the first, try stepping the reflectance on along the round's
  # change (kept if the objective falls): on four Mitsuba scenes +0.13 to +0.83 dB of relit
  # PSNR-H; on the 100K benchmark 1.0 dB less albedo (docs/benchmarks.md, "Eleventh session").
  extrapolation: true
  # Relative error of the radiance of basis BRDFs sharper than the map's texels (Phong 500
  # at n = 32): after the alternation, one more blending step (lights and materials fixed)
  # divides a sample's weight by 1 + (this x that radiance / the residuals' robust scale)^2.
  # 0.5: +0.2 to +2.0 dB of albedo in the images of the four glossy Mitsuba scenes,
  # eval_glossy's worst held-out view 29.69 -> 31.32 dB, +2.7 dB of albedo on the 100K
  # benchmark, in under 3 s; the training photos' highlights are fitted less closely
  # (docs/benchmarks.md, "Fifteenth session"). 0 skips the step.
  unresolved_error: 0.5
  # 0: blend the k-means materials only (the paper's model, in which a vertex's blending
  # weights scale its albedo and its highlights together). > 0: add one pure specular
  # material per non-Lambert basis BRDF, blended per vertex, with this relative ridge on
  # those weights, added after the second iteration for the lobes that carry at least
  # vertex_specular_share of the predicted radiance (so a diffuse object gets none).
  # 0.01: +2.2 to +3.0 dB of albedo in the images of three glossy Mitsuba scenes and
  # +0.4 to +1.6 dB relit; the diffuse scenes and the demo unchanged; the 100K benchmark
  # 154.5 s against 229.6 s, albedo 26.08 against 25.00 dB (docs/benchmarks.md,
  # "Seventeenth session").
  vertex_specular: 0.01
  vertex_specular_share: 0.01
  # After the alternation (and unresolved_error's step), each observed vertex's diffuse albedo
  # solved freely per channel, the lights and specular weights fixed: a blend of the materials
  # cannot hold a texture's hue. eval_diffuse +0.63 dB of albedo in the held-out images
  # (29.73 -> 30.36), eval_glossy +0.08 (docs/benchmarks.md, "Nineteenth session").
  free_albedo: true
  # Then rounds of the lighting step (for the free albedo) and the free albedo again, to the
  # tol rule: the lights follow the free albedo instead of what a blend of the materials
  # explains. eval_diffuse (13 rounds): light direction 7.54 -> 4.55 degrees, albedo in
  # the held-out images 30.36 -> 30.65 dB; eval_glossy (7 rounds) 29.06 -> 29.59
  # (docs/benchmarks.md, "Twentieth session").
  free_albedo_iterations: 30
  # Last, the footprint's blur taken out of the free albedo: a sample averages its photo over a
  # footprint, so a vertex's samples see it blended with its 1-ring. The blur per vertex comes
  # from its samples' footprints (samples.footprint_scale, psf_px), the regularisation from
  # each vertex's least-squares variance. Albedo in the held-out images: eval_glossy
  # 29.59 -> 30.05 dB, eval_diffuse 30.65 -> 31.02, eval_glossy_noisy unchanged
  # (docs/benchmarks.md, "Twenty-first session").
  albedo_deblur: true
  # The photos' point spread for albedo_deblur (a Gaussian's standard deviation, pixels).
  psf_px: 0.5
  seed: 0
  # Lighting QP: Laplacian weight (relative to max diag), robust loss, solver limits.
  smoothness: 1.0e-3
  # Candidates for choosing it per photo and channel by hold-out validation ([]: fixed).
  smoothness_grid: []
  holdout_fraction: 0.2
  # Robust loss: l1 (smoothed), huber (delta from the residuals' MAD) or none (least squares).
  # huber gave a better albedo on three of the four Mitsuba scenes, none the best on the clean
  # diffuse one; huber took the 100K benchmark to 670 s against 163 s (docs/benchmarks.md,
  # "Thirteenth session").
  irls: l1
  irls_iterations: 2
  # Laplacian weight of the reweighted passes: first_pass sets it once, from the first pass
  # (one objective for IRLS to descend); each_pass re-measures it on each reweighted Gram.
  reweighted_smoothness: first_pass
  # Edge-preserving prior (0: quadratic): Huber on the texel differences, threshold this x the
  # map's mean texel, so a small bright source is not spread over its neighbours.
  smoothness_huber: 0
  # Arithmetic of the lighting Gram's products. float32: the lighting steps take about 0.8 x
  # as long; the last IRLS pass's map is checked against the exact objective and solved again
  # in float64 if the check fails (docs/benchmarks.md). float64: every product in float64
  # (for noise-free data, where float32 bounds the fit).
  gram_precision: float32
  qp_tol: 1.0e-10
  qp_max_iter: 200

relight:
  # Lat-long EXR height per photo.
  envmap_height: 128

sfm:
  # Reconstructed geometry only. Longest side SIFT sees, keypoints per photo.
  max_image_size: 1600
  max_num_features: 4096
  # auto: exhaustive up to exhaustive_max_photos photos, retrieval (bag of words) beyond.
  matcher: auto
  exhaustive_max_photos: 60
  retrieval_neighbours: 40
  sequential_overlap: 10
  # per_image for Internet photos; single when one camera took every photo.
  camera_mode: per_image
  camera_model: SIMPLE_RADIAL
  default_focal_length_factor: 1.2
  min_num_inliers: 15
  # 2D-3D inliers to register a photo (COLMAP: 30; 15 registers far more masked photos).
  abs_pose_min_num_inliers: 15
  triangulate_two_view_tracks: false
  min_registered: 3
  seed: 0

mvs:
  # Dense matching on the max_views photos with the most triangulated keypoints (0: all).
  max_views: 40
  # Stereo scale of the undistorted photos, sources per photo, plane hypotheses.
  image_scale: 0.5
  num_sources: 6
  best_k: 3
  num_depths: 64
  window_radius: 4
  refine_iterations: 4
  min_ncc: 0.3
  min_consistent: 1
  fusion_min_pixels: 2
  # auto: COLMAP's CUDA PatchMatch where pycolmap has CUDA, else the CPU plane sweep.
  patch_match: auto
  poisson_depth: 8
  poisson_trim: 4.0

mesh:
  # Most vertices of the mesh every later stage reads.
  vertex_budget: 100000
  min_component_fraction: 0.01
  max_hole_edges: 100
  spike_factor: 4.0
  crop_margin: 0.05
  crop_percentile: 1.0

report:
  # Longest side in pixels of every picture in results/<scene>/report/report.html.
  size: 256
  # Light probes the model is relit under besides two synthetic skies: lat-long .hdr/.exr
  # files in the world frame (+Z up), paths relative to the working directory.
  probes: []
