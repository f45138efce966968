"""The stages that can already run on the real Statue of Liberty photos (../shared/data)."""

import numpy as np
import pytest
import yaml

from relight.imageio import read_mask, read_photo
from relight.inventory import build_inventory
from relight.linearise import LineariseOptions, linearise
from relight.scene import load_scene

from .conftest import ROOT, SHARED_DATA

LIBERTY = SHARED_DATA / "liberty"
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not (LIBERTY / "images").is_dir(), reason="no ../shared/data/liberty"),
]


@pytest.fixture(scope="module")
def liberty_inventory():
    return build_inventory(LIBERTY / "images", masks_dir=LIBERTY / "masks")


class TestLiberty:
    def test_scene_file_validates_when_pointed_at_the_data(self, tmp_path):
        schema = yaml.safe_load((ROOT / "workflow/schemas/scene.schema.yaml").read_text())
        shipped = yaml.safe_load((ROOT / "config/scenes/liberty.yaml").read_text())
        shipped["photos"] = str(LIBERTY / "images")
        shipped["masks"] = str(LIBERTY / "masks")
        (tmp_path / "liberty.yaml").write_text(yaml.safe_dump(shipped))
        scene = load_scene(tmp_path / "liberty.yaml", schema)
        assert scene.name == "liberty" and scene.geometry_source == "reconstruct"

    def test_every_photo_decodes_and_has_a_mask(self, liberty_inventory):
        assert len(liberty_inventory["photos"]) == 135
        assert liberty_inventory["skipped"] == []
        assert all(p["mask"] for p in liberty_inventory["photos"])

    def test_linearise_a_real_photo(self, liberty_inventory):
        entry = liberty_inventory["photos"][0]
        photo = read_photo(entry["path"])
        mask = read_mask(entry["mask"], photo.pixels.shape[:2])
        result = linearise(photo, mask, LineariseOptions())
        assert result.rgb.dtype == np.float32 and result.rgb.shape == photo.pixels.shape
        assert 0 < result.stats["valid"] <= result.stats["object_pixels"] == mask.sum()
        assert not result.valid[~mask].any()
        # sRGB decoding darkens mid-tones: linear < encoded for values in (0, 1)
        mid = (photo.pixels > 0.1) & (photo.pixels < 0.9)
        assert np.all(result.rgb[mid] < photo.pixels[mid])
