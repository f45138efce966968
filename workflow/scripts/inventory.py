"""List the usable photos of a scene (checkpoint inventory)."""

from relight.inventory import build_inventory, geometry_note, write_inventory
from relight.logs import configure

log = configure(snakemake.log[0])
src = snakemake.params.sources
log.info("%s", geometry_note(src["geometry"], src["cameras"]))
result = build_inventory(
    src["photos"],
    masks_dir=src["masks"],
    cameras_dir=src["cameras"],
    on_unreadable=snakemake.params.on_unreadable,
    encoding=src["encoding"],
)
write_inventory(snakemake.output.inventory, result)
