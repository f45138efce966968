"""Sample one photo at every vertex that sees it (rule samples_photo)."""

from pathlib import Path

from relight.cameras import read_colmap_model
from relight.imageio import read_exr, read_mask
from relight.logs import configure
from relight.mesh import load_mesh
from relight.raycast import RayCaster
from relight.samples import SampleOptions, sample_photo

configure(snakemake.log[0])
stem = snakemake.wildcards.photo
mesh = load_mesh(snakemake.input.mesh)
views = [v for v in read_colmap_model(snakemake.input.cameras) if Path(v.name).stem == stem]
if len(views) != 1:
    raise ValueError(
        f"{snakemake.input.cameras}: expected one camera for photo {stem}, found {len(views)}"
    )
image = read_exr(snakemake.input.image)[..., :3]
valid = read_mask(snakemake.input.mask, image.shape[:2])
result = sample_photo(
    mesh,
    views[0],
    image,
    valid,
    RayCaster(mesh.vertices, mesh.faces, threads=1),
    SampleOptions(**snakemake.params.options),
)
result.save(snakemake.output.samples, photo=views[0].name)
