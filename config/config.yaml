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
  # Octahedral map side (n x n directions per vertex).
  resolution: 32
  # Rays per texel side (1: one bit per texel; more: visible fraction).
  supersample: 1
  # Ray-origin offset along the normal, fraction of the bounding-box diagonal.
  offset: 1.0e-4

samples:
  # Views more grazing than this cosine to the normal get zero confidence.
  min_cos_view: 0.1
  # Offset of the camera-occlusion ray origin, fraction of the bounding-box diagonal.
  occlusion_offset: 1.0e-4
  # Filter footprint relative to the vertex's projected area.
  footprint_scale: 1.0
  # Vertices projecting closer than this to the border get no sample (pixels).
  border_px: 2.0
  # Footprints less valid than this (overexposed, masked pixels) get zero confidence.
  min_valid_fraction: 0.98
