"""Decode one photo to linear RGB with its validity mask (rule linearise)."""

import json
from pathlib import Path

from relight.imageio import atomic_path, read_mask, read_photo, write_exr, write_mask
from relight.linearise import Encoding, LineariseOptions, decoding_summary, linearise
from relight.logs import configure

log = configure(snakemake.log[0])
photo = read_photo(snakemake.input.photo)
mask_file = snakemake.input.get("mask")
user_mask = read_mask(mask_file, photo.pixels.shape[:2]) if mask_file else None
options = LineariseOptions(encoding=Encoding(snakemake.params.encoding), **snakemake.params.options)
decoding = decoding_summary(photo, options)
log.info("%s: %s", snakemake.input.photo, decoding)
result = linearise(photo, user_mask, options)
write_exr(snakemake.output.image, result.rgb)
write_mask(snakemake.output.mask, result.valid)
with atomic_path(Path(snakemake.output.stats)) as tmp:
    Path(tmp).write_text(
        json.dumps(
            {"photo": str(snakemake.input.photo), "decoding": decoding, **result.stats}, indent=2
        )
    )
log.info("%s: %s", snakemake.input.photo, result.stats)
