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
        type: integer
        enum: [8, 16, 32, 64, 128]
        description: Side n of the n x n octahedral map.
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
        description: Scale of the filter footprint relative to the vertex's projected area (1 = its area).
        default: 1.0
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
