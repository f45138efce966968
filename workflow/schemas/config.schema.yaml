$schema: "https://json-schema.org/draft/2020-12/schema"
description: >
  Workflow configuration (config/config.yaml, overridable with --config KEY=VALUE).
  Holds the science: resolutions, thresholds, regularisation. Threads and resources belong to
  rules and profiles.
type: object
additionalProperties: false
properties:
  scene:
    type: string
    description: >
      Scene to run when no target is given: a name (config/scenes/NAME.yaml) or a path to a
      scene file anywhere.
    default: demo
  results:
    type: string
    description: Root folder of all outputs; each scene writes to RESULTS/SCENE/.
    default: results
  on_unreadable_photo:
    type: string
    enum: [skip, fail]
    description: >
      What an undecodable photo does: skip it with a logged warning naming it (listed in
      inventory.json), or fail the run.
    default: skip
  linearise:
    type: object
    description: Decoding to linear RGB and the validity mask of each photo.
    additionalProperties: false
    default: {}
    properties:
      overexposure_level:
        type: number
        exclusiveMinimum: 0
        maximum: 1
        description: >
          Encoded level (0-1) at or above which a channel counts as overexposed in integer
          photos (8/16 bit); such pixels are masked.
        default: 0.98
      float_saturation:
        type: [number, "null"]
        exclusiveMinimum: 0
        description: Linear level at or above which a pixel of an HDR (EXR/HDR) photo is masked; null never masks.
        default: null
      dilate_px:
        type: integer
        minimum: 0
        description: Radius in pixels by which the overexposure mask is dilated.
        default: 2
  visibility:
    type: object
    description: Per-vertex occlusion over the sphere of directions (world-frame octahedral map).
    additionalProperties: false
    default: {}
    properties:
      resolution:
        type: [integer, string]
        enum: [auto, 8, 16, 32, 64, 128]
        description: >
          Side n of the n x n octahedral map, or auto: the smallest of 16, 32, 64 (at most
          max_resolution) whose texels are no wider than the sharpest lobe of the scene's
          basis (relight.mapres; Lambert only: 16, Phong N = 50: 32, N = 200 or sharper: 64).
          Every later stage reads n from visibility/visibility.npz; visibility/visibility.json
          records the choice.
        default: auto
      max_resolution:
        type: integer
        enum: [16, 32, 64]
        description: >
          The largest n that auto picks. 64 costs 4.7x the visibility and 7.6x the transport
          of 32, for forward-model accuracy the fit cannot use (docs/benchmarks.md, "Map
          resolution per material").
        default: 32
      supersample:
        type: integer
        minimum: 1
        maximum: 8
        description: ss x ss rays per texel; 1 stores one bit per texel, more stores the visible fraction.
        default: 1
      offset:
        type: number
        exclusiveMinimum: 0
        description: Ray-origin offset along the normal, as a fraction of the bounding-box diagonal.
        default: 1.0e-4
  samples:
    type: object
    description: Projection of every vertex into every photo.
    additionalProperties: false
    default: {}
    properties:
      min_cos_view:
        type: number
        minimum: 0
        maximum: 1
        description: >
          Samples whose view direction makes cos(angle to the normal) below this get zero
          confidence (grazing views).
        default: 0.1
      occlusion_offset:
        type: number
        exclusiveMinimum: 0
        description: Offset of the camera-occlusion ray origin along the normal, fraction of the bounding-box diagonal.
        default: 1.0e-4
      footprint_scale:
        type: number
        exclusiveMinimum: 0
        description: Radius of the filter footprint relative to the vertex's area as a disc in its tangent plane (1 = its whole area, 0.5 = a quarter).
        default: 0.5
      border_px:
        type: number
        minimum: 0
        description: Vertices projecting closer than this to the image border get no sample.
        default: 2.0
      min_valid_fraction:
        type: number
        exclusiveMinimum: 0
        maximum: 1
        description: >
          A sample whose footprint has less than this fraction of valid pixels (not overexposed,
          invalid or outside the mask) gets zero confidence; its colour averages the valid ones.
        default: 0.98
  transport:
    type: object
    description: >
      The light-transport rows of every sample (sparse Haar rows per basis BRDF, at the
      visibility's map resolution).
    additionalProperties: false
    default: {}
    properties:
      keep:
        type: integer
        minimum: 1
        description: Haar coefficients kept per row (K); at most n^2.
        default: 128
      method:
        type: string
        enum: [direct, rotation]
        description: >
          direct: basis BRDFs evaluated at the world texel directions (exact up to
          quadrature); rotation: local-frame tables carried to the world frame by sampled
          rotations (Wang et al. 2006).
        default: direct
      supersample:
        type: integer
        minimum: 1
        maximum: 8
        description: Sub-texels per texel side when integrating the BRDF slices.
        default: 2
      chunk:
        type: integer
        minimum: 1
        description: Samples per batch (memory about chunk x lobes x n^2 x 16 bytes).
        default: 4096
  inverse:
    type: object
    description: The inverse renderer's alternation (ALGORITHMS.md 5.4).
    additionalProperties: false
    default: {}
    properties:
      max_iterations:
        type: integer
        minimum: 1
        description: >
          Most outer iterations (lighting, blending weights, materials, gauge); the fit stops
          sooner when the robust objective falls by less than tol in one iteration.
        default: 30
      tol:
        type: number
        minimum: 0
        description: Stop when the robust objective falls by less than this fraction in an iteration.
        default: 1.0e-3
      lighting_rows_per_texel:
        type: number
        minimum: 0
        description: >
          Most samples per photo in the lighting step, as a multiple of the n^2 texels of a
          map, drawn once at random (seeded); 0 uses all. The material step always uses every
          sample.
        default: 8
      material_iterations:
        type: integer
        minimum: 1
        description: >
          Rounds of blending weights, materials and gauge (IRLS weights from the latest
          residuals) per lighting step; cheap next to a lighting step.
        default: 4
      blend_l1:
        type: number
        minimum: 0
        description: L1 weight of the blending weights, relative to the per-vertex Gram's diagonal (0, the default, adds none).
        default: 0.0
      reference_albedo:
        type: number
        exclusiveMinimum: 0
        description: >
          The gauge: mean diffuse albedo over the observed vertices in every channel (the
          lighting carries the rest of the light/albedo scale).
        default: 0.5
      specular_fraction:
        oneOf:
          - type: number
            minimum: 0
          - type: array
            minItems: 1
            items:
              type: number
              minimum: 0
        description: >-
          Initial weight of the specular basis BRDFs relative to the diffuse albedo. With a list,
          the first outer iteration runs from each value and the lowest robust objective goes on.
        default: [0.0, 0.05]
      seed:
        type: integer
        minimum: 0
        description: Seed of the k-means initialisation and the lighting-row draw.
        default: 0
      smoothness:
        type: number
        minimum: 0
        description: Laplacian weight of the lighting QP relative to the largest diagonal entry of its Gram.
        default: 1.0e-3
      drop_lobe_share:
        type: number
        minimum: 0
        description: >
          A specular basis BRDF whose share of the predicted radiance stays below this for two
          outer iterations is dropped (weights fixed at 0, its transport rows no longer read);
          0 keeps every lobe.
        default: 1.0e-4
      unresolved_error:
        type: number
        minimum: 0
        description: >
          Relative error of the radiance predicted by the basis BRDFs sharper than the map's
          texels; after the alternation, one more blending step (per-vertex albedo, lights and
          materials fixed) divides a sample's weight by 1 + (this x that radiance / the
          residuals' robust scale)^2. 0 skips the step.
        default: 0.5
      vertex_specular:
        type: number
        minimum: 0
        description: >
          0 blends the k-means materials only (the paper's model: a vertex's blending weights
          scale its albedo and its highlights together). A positive value adds one pure
          specular material per non-Lambert basis BRDF, blended per vertex, and is the
          relative ridge weight on those blending weights. They are added after the second
          iteration, for the lobes with at least vertex_specular_share of the radiance.
        default: 0.01
      free_albedo:
        type: boolean
        description: >
          After the alternation, solve each observed vertex's diffuse albedo freely per
          channel with the lights and specular weights fixed (a blend of the materials cannot
          hold a texture's hue); the gauge is met again on it.
        default: true
      free_albedo_iterations:
        type: integer
        minimum: 0
        description: >
          With free_albedo, the most rounds that follow its step, each the lighting step and
          then the free albedo again; they stop when the robust objective falls by less than
          tol in a round (a round that raises it is undone). 0 runs the free albedo step
          alone; without free_albedo there are no rounds.
        default: 30
      albedo_deblur:
        type: boolean
        description: >
          With free_albedo, last, undo the footprint's blur of the free albedo (a vertex's
          samples see it blended with its 1-ring): the blur per vertex from its samples'
          footprints (samples.footprint_scale, psf_px), regularised by each vertex's
          least-squares variance; the gauge is met again.
        default: true
      psf_px:
        type: number
        minimum: 0
        description: >
          The photos' point spread for albedo_deblur: a Gaussian's standard deviation in
          pixels.
        default: 0.5
      vertex_specular_share:
        type: number
        minimum: 0
        description: >
          The share of the predicted radiance a lobe needs after the second iteration to get
          a pure specular material (vertex_specular).
        default: 0.01
      extrapolation:
        type: boolean
        description: >
          In the material rounds from the second on, step the materials and blending weights
          on along the round's change and keep the step if the robust objective falls (two
          objective evaluations per round).
        default: true
      smoothness_grid:
        type: array
        items: {type: number, exclusiveMinimum: 0}
        description: >
          Candidate relative Laplacian weights; when not empty, each photo and channel's
          lighting solve picks one by hold-out validation on its own samples (smoothness is
          then unused).
        default: []
      holdout_fraction:
        type: number
        exclusiveMinimum: 0
        maximum: 0.5
        description: Fraction of a lighting solve's samples held out to choose the smoothness.
        default: 0.2
      irls:
        type: string
        enum: [l1, huber, none]
        description: Robust loss of the lighting and material steps (IRLS, restarted every iteration).
        default: l1
      irls_iterations:
        type: integer
        minimum: 1
        description: Reweighted solves per lighting step.
        default: 2
      reweighted_smoothness:
        type: string
        enum: [first_pass, each_pass]
        description: >-
          Laplacian weight of the reweighted passes: set once from the first pass
          (first_pass), or from each pass's reweighted Gram (each_pass, the old behaviour).
        default: first_pass
      smoothness_huber:
        type: number
        minimum: 0
        description: >-
          0: the quadratic Laplacian prior. c > 0: an edge-preserving (Huber) prior on the
          texel differences, threshold c x the map's mean texel, so that a small bright source
          is not spread over its neighbours.
        default: 0
      gram_precision:
        type: string
        enum: [float32, float64]
        description: >-
          Arithmetic of the lighting Gram's products. float32: summed in float64, and the last
          IRLS pass's map checked against the exact float64 objective (solved again in float64
          if its KKT residual exceeds 1e-5).
        default: float32
      qp_tol:
        type: number
        exclusiveMinimum: 0
        maximum: 1.0e-8
        description: KKT tolerance of every lighting QP solve.
        default: 1.0e-10
      qp_max_iter:
        type: integer
        minimum: 1
        description: Most active-set iterations (factorisations) per lighting QP.
        default: 200
  relight:
    type: object
    description: Outputs of the inverse renderer.
    additionalProperties: false
    default: {}
    properties:
      envmap_height:
        type: integer
        minimum: 8
        description: Height of the lat-long EXR written per photo (width is twice it).
        default: 128
  sfm:
    type: object
    description: >
      Structure from motion (scenes with geometry source reconstruct): SIFT inside the masks,
      matching, incremental mapping, upright alignment, undistortion (relight.sfm.SfmOptions).
      Threads come from the rule (--set-threads sfm=N).
    additionalProperties: false
    default: {}
    properties:
      max_image_size:
        type: integer
        minimum: 64
        description: Longest side, in pixels, that SIFT sees (photos are downscaled, never upscaled).
        default: 1600
      max_num_features:
        type: integer
        minimum: 64
        description: SIFT keypoints kept per photo (the strongest).
        default: 4096
      matcher:
        type: string
        enum: [auto, exhaustive, retrieval, sequential]
        description: >
          Which pairs are matched: exhaustive (all pairs), retrieval (each photo with its most
          similar photos by a bag of words learned from the collection), sequential (name
          order: videos, turntables), auto (exhaustive up to exhaustive_max_photos photos).
        default: auto
      exhaustive_max_photos:
        type: integer
        minimum: 2
        description: Largest collection that matcher auto matches exhaustively.
        default: 60
      retrieval_neighbours:
        type: integer
        minimum: 1
        description: Photos matched with each photo by the retrieval matcher.
        default: 40
      sequential_overlap:
        type: integer
        minimum: 1
        description: Neighbours in name order matched by the sequential matcher.
        default: 10
      camera_mode:
        type: string
        enum: [per_image, single, auto]
        description: >
          Intrinsics sharing: per_image (Internet photos), single (one camera took every
          photo), auto (COLMAP's grouping by size and EXIF focal length).
        default: per_image
      camera_model:
        type: string
        description: COLMAP camera model of the photos (SIMPLE_RADIAL, RADIAL, OPENCV, PINHOLE...).
        default: SIMPLE_RADIAL
      default_focal_length_factor:
        type: number
        minimum: 0.1
        maximum: 10
        description: Focal-length prior as a multiple of the longest side, for photos without EXIF focal length.
        default: 1.2
      min_num_inliers:
        type: integer
        minimum: 5
        description: Verified matches an image pair needs to count.
        default: 15
      abs_pose_min_num_inliers:
        type: integer
        minimum: 6
        description: 2D-3D inliers a photo needs to be registered (COLMAP's default is 30).
        default: 15
      triangulate_two_view_tracks:
        type: boolean
        description: Also keep 3D points seen by only two photos.
        default: false
      min_registered:
        type: integer
        minimum: 3
        description: Fewest registered photos accepted; fewer ends the run with what to try.
        default: 3
      seed:
        type: integer
        minimum: 0
        description: Seed of COLMAP's random number generators and of the retrieval vocabulary.
        default: 0
  mvs:
    type: object
    description: >
      Dense matching, fusion and surface (relight.mvs): the CPU plane sweep, or COLMAP's CUDA
      PatchMatch where pycolmap has CUDA; then COLMAP fusion and Poisson meshing.
    additionalProperties: false
    default: {}
    properties:
      max_views:
        type: integer
        minimum: 0
        description: >
          Registered photos used for dense matching: the ones with the most triangulated
          keypoints (sharp, well-overlapping photos); 0 uses all. Every registered photo is
          still sampled; this only bounds the depth maps (the stage's cost).
        default: 40
      image_scale:
        type: number
        exclusiveMinimum: 0
        maximum: 1
        description: Downscaling of the undistorted photos for stereo.
        default: 0.5
      num_sources:
        type: integer
        minimum: 1
        description: Source photos per reference photo, chosen from the shared sparse points.
        default: 6
      best_k:
        type: integer
        minimum: 1
        description: Best sources whose NCC is averaged per pixel (at most num_sources).
        default: 3
      num_depths:
        type: integer
        minimum: 2
        description: Plane hypotheses per reference photo, uniform in inverse depth.
        default: 64
      window_radius:
        type: integer
        minimum: 1
        maximum: 15
        description: Half size of the NCC window, pixels at the stereo scale.
        default: 4
      refine_iterations:
        type: integer
        minimum: 0
        maximum: 20
        description: Rounds of local depth refinement after the sweep.
        default: 4
      min_ncc:
        type: number
        minimum: -1
        exclusiveMaximum: 1
        description: Pixels whose best aggregated NCC is lower are invalid.
        default: 0.3
      min_consistent:
        type: integer
        minimum: 0
        description: Sources that must agree with a pixel's depth (geometric filter).
        default: 1
      fusion_min_pixels:
        type: integer
        minimum: 1
        description: Pixels of other photos merged into a fused point before it is kept.
        default: 2
      patch_match:
        type: string
        enum: [auto, cpu, cuda]
        description: >
          Depth maps from the CPU plane sweep (cpu), COLMAP's PatchMatch (cuda, needs a
          pycolmap built with CUDA), or cuda when available (auto).
        default: auto
      poisson_depth:
        type: integer
        minimum: 5
        maximum: 12
        description: Octree depth of the screened Poisson surface.
        default: 8
      poisson_trim:
        type: number
        minimum: 0
        description: Poisson density trimming (COLMAP's 10 empties clouds of ~5e4 points; 4 keeps them).
        default: 4.0
  mesh:
    type: object
    description: >
      Crop to the sparse points' box, clean, simplify and orient the surface
      (relight.meshclean.MeshCleanOptions).
    additionalProperties: false
    default: {}
    properties:
      vertex_budget:
        type: integer
        minimum: 4
        description: Most vertices of the mesh; larger surfaces are simplified (quadric edge collapse).
        default: 100000
      min_component_fraction:
        type: number
        minimum: 0
        maximum: 1
        description: Components with fewer faces than this fraction of the largest are removed.
        default: 0.01
      max_hole_edges:
        type: integer
        minimum: 0
        description: Holes bounded by at most this many edges are closed.
        default: 100
      spike_factor:
        type: number
        minimum: 0
        description: A vertex farther than this times its one-ring radius from the ring's centroid is a spike (0 disables).
        default: 4.0
      crop_margin:
        type: number
        minimum: 0
        description: Margin of the crop box around the sparse points, fraction of its diagonal.
        default: 0.05
      crop_percentile:
        type: number
        minimum: 0
        exclusiveMaximum: 50
        description: The crop box spans these to 100 minus these percentiles of the sparse points.
        default: 1.0
  report:
    type: object
    description: >
      The self-contained HTML report of a scene (results/SCENE/report/report.html,
      relight.report): photos, geometry, lighting, relit views, errors, timings.
    additionalProperties: false
    default: {}
    properties:
      size:
        type: integer
        minimum: 16
        description: Longest side in pixels of every picture in the report (never enlarged).
        default: 256
      probes:
        type: array
        items:
          type: string
        description: >
          Light probes the model is relit under, besides two synthetic skies: lat-long linear
          HDR files (.hdr/.exr, 2:1, world frame), paths relative to the working directory.
        default: []
