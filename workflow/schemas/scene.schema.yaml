$schema: "https://json-schema.org/draft/2020-12/schema"
description: >
  A scene file (config/scenes/NAME.yaml, or any path given as scene=PATH). Relative paths are
  resolved against the folder holding the scene file. Either photos (+ geometry) or a
  synthetic block.
type: object
additionalProperties: false
properties:
  name:
    type: string
    description: Name of the results folder; defaults to the scene file's stem.
    default: null
  description:
    type: string
    description: Free text shown in logs and reports.
    default: ""
  photos:
    type: string
    description: Folder of photos (JPEG, PNG 8/16 bit, TIFF, EXR, HDR). Required unless synthetic.
  masks:
    type: [string, "null"]
    description: >
      Optional folder of foreground masks, one per photo with the same stem (any image format,
      nonzero = object).
    default: null
  encoding:
    type: string
    enum: [srgb, linear]
    description: How the photos' pixel values relate to radiance; EXR/HDR photos must be linear.
    default: srgb
  geometry:
    type: object
    description: Where the mesh and the cameras come from.
    additionalProperties: false
    default: {source: reconstruct}
    properties:
      source:
        type: string
        enum: [given, reconstruct]
        description: >
          given: a mesh plus a COLMAP model of the cameras; reconstruct: SfM/MVS from the photos.
        default: reconstruct
      mesh:
        type: string
        description: Mesh file (PLY, OBJ, OFF, STL) in the cameras' world frame (source given).
      cameras:
        type: string
        description: Folder of a COLMAP sparse model (text or binary) whose image names are the photos' file names (source given).
  reflectance:
    type: object
    description: The reflectance model fitted by the inverse renderer.
    additionalProperties: false
    default: {}
    properties:
      n_materials:
        type: integer
        minimum: 1
        description: Materials M found by the HSV k-means initialisation and refined.
        default: 3
      basis:
        type: string
        enum: [phong, merl]
        description: >
          phong: Lambert plus normalised Phong lobes of the given exponents (the paper's
          synthetic set); merl: Lambert plus the lobes of the largest k-means clusters of a
          file of one-lobe Lafortune fits of measured materials (the paper's basis).
        default: phong
      exponents:
        type: array
        items: {type: number, exclusiveMinimum: 0}
        description: Phong exponents of the specular lobes (basis phong).
        default: [50, 500]
      merl_fits:
        type: [string, "null"]
        description: CSV of one-lobe Lafortune fits (basis merl), e.g. Ngan et al. 2005's MERL fits.
        default: null
      n_lobes:
        type: integer
        minimum: 1
        description: Specular lobes kept from the largest clusters (basis merl); 6 gives the paper's 7 BRDFs.
        default: 6
      n_clusters:
        type: integer
        minimum: 1
        description: k-means clusters of the fits (basis merl).
        default: 10
  synthetic:
    type: object
    description: Render the photos with ground truth (relight.synthetic) instead of reading a folder.
    additionalProperties: false
    properties:
      mesh:
        type: string
        description: "'procedural' (a displaced sphere) or a mesh file."
        default: procedural
      up_axis:
        type: string
        enum: ["y", "z"]
        description: Up axis of the mesh file; the scene is made +Z up.
        default: "z"
      subdivisions:
        type: integer
        minimum: 1
        maximum: 7
        description: Icosphere subdivisions of the procedural mesh (5 = 10242 vertices).
        default: 5
      n_photos:
        type: integer
        minimum: 1
        description: Number of photos.
        default: 12
      n_test_photos:
        type: integer
        minimum: 0
        description: >
          Extra photos from other viewpoints under other lights, rendered (linear EXR) into
          synthetic/test/ and never fitted: the held-out set of the evaluate rule.
        default: 0
      width:
        type: integer
        minimum: 16
        description: Photo width in pixels.
        default: 256
      height:
        type: integer
        minimum: 16
        description: Photo height in pixels.
        default: 256
      fov_deg:
        type: number
        exclusiveMinimum: 0
        exclusiveMaximum: 170
        description: Horizontal field of view in degrees.
        default: 40
      elevation_deg:
        type: array
        items: {type: number, minimum: -90, maximum: 90}
        minItems: 2
        maxItems: 2
        description: Range of camera elevations above the horizon, degrees.
        default: [-10, 55]
      spp:
        type: integer
        minimum: 1
        description: Mitsuba samples per pixel of the training photos.
        default: 64
      test_spp:
        type: [integer, "null"]
        minimum: 1
        description: >
          Samples per pixel of the held-out photos, the references of the relit error
          measures (their Monte Carlo noise lowers every PSNR measured against them). Absent
          or null: spp. No default is filled in, so a scene without it keeps its cached photos.
      max_depth:
        type: integer
        minimum: 1
        description: Mitsuba path depth; 2 = direct light with shadows only (what the model holds).
        default: 2
      envmaps:
        type: array
        items: {type: string}
        description: Light probes (lat-long .hdr/.exr), photo k under probe k mod len rotated about +Z; empty = a sky with a sun per photo.
        default: []
      same_light:
        type: boolean
        description: >
          Every training photo under one and the same light (the first probe at one azimuth, or
          one sky); the held-out photos keep lights of their own.
        default: false
      envmap_height:
        type: integer
        minimum: 8
        description: Height of the true lat-long maps (width is twice it).
        default: 128
      format:
        type: string
        enum: [png, exr]
        description: png = 8-bit sRGB, clipped (overexposure occurs); exr = linear float.
        default: png
      clip_fraction:
        type: number
        minimum: 0
        exclusiveMaximum: 0.5
        description: Fraction of object pixels whose brightest channel reaches 1 after exposure.
        default: 0.01
      materials:
        type: array
        minItems: 1
        description: Material regions; each a base diffuse colour and specular lobe weights.
        items:
          type: object
          additionalProperties: false
          required: [colour]
          properties:
            colour:
              type: array
              items: {type: number, minimum: 0, maximum: 1}
              minItems: 3
              maxItems: 3
              description: Linear RGB base albedo.
            lobes:
              type: array
              items: {type: number, minimum: 0}
              description: Weight of each lobe of lobe_exponents.
              default: []
        default:
          - {colour: [0.70, 0.32, 0.20], lobes: [0.0, 0.0]}
          - {colour: [0.20, 0.45, 0.70], lobes: [0.25, 0.0]}
          - {colour: [0.75, 0.72, 0.50], lobes: [0.0, 0.15]}
      lobe_exponents:
        type: array
        items: {type: number, exclusiveMinimum: 0}
        description: Exponents of the normalised Phong (Lafortune) lobes.
        default: [50, 500]
      texture_wavelength:
        type: number
        exclusiveMinimum: 0
        description: Albedo texture wavelength, fraction of the object's bounding radius.
        default: 0.25
      texture_contrast:
        type: number
        minimum: 0
        exclusiveMaximum: 1
        description: Albedo modulation depth.
        default: 0.6
      noise:
        type: number
        minimum: 0
        exclusiveMaximum: 1
        description: Relative Gaussian noise added to every pixel of the training photos (0.01 = 1 %).
        default: 0.0
      outlier_fraction:
        type: number
        minimum: 0
        exclusiveMaximum: 1
        description: Fraction of each training photo's object pixels replaced by random colours.
        default: 0.0
      seed:
        type: integer
        description: Random seed; same seed, same scene.
        default: 0
