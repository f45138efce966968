"""Tests of relight.scene: resolving, validating and defaulting scene files."""

from pathlib import Path

import pytest
import yaml

from relight.scene import (
    SceneError,
    check_numbers_not_text,
    fill_defaults,
    list_photos,
    load_scene,
    resolve_scene,
)

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = yaml.safe_load((ROOT / "workflow/schemas/scene.schema.yaml").read_text())


def _write(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


class TestResolveScene:
    def test_named_scene(self):
        assert resolve_scene("demo", ROOT / "config/scenes") == ROOT / "config/scenes/demo.yaml"

    def test_path_anywhere(self, tmp_path):
        p = _write(tmp_path / "mine.yaml", {"synthetic": {}})
        assert resolve_scene(str(p), ROOT / "config/scenes") == p

    @pytest.mark.parametrize("bad", ["../etc", "a/../b", "..", ".hidden", "a b"])
    def test_unsafe_names_rejected(self, bad):
        with pytest.raises(SceneError, match=r"not allowed|does not exist"):
            resolve_scene(bad, ROOT / "config/scenes")

    def test_unknown_name_lists_known(self):
        with pytest.raises(SceneError, match=r"known: .*demo"):
            resolve_scene("nosuchscene", ROOT / "config/scenes")


class TestLoadScene:
    def test_every_shipped_scene_validates(self):
        for path in sorted((ROOT / "config/scenes").glob("*.yaml")):
            if path.stem == "liberty" and not (ROOT / "data/liberty/images").is_dir():
                continue  # its photos are not part of the repository
            scene = load_scene(path, SCHEMA)
            assert scene.name == path.stem

    def test_defaults_filled(self, tmp_path):
        scene = load_scene(_write(tmp_path / "s.yaml", {"synthetic": {"n_photos": 3}}), SCHEMA)
        syn = scene.data["synthetic"]
        assert syn["n_photos"] == 3 and syn["width"] == 256 and syn["lobe_exponents"] == [50, 500]
        assert scene.encoding == "srgb" and scene.geometry_source == "given"

    def test_every_bench_scene_validates(self):
        paths = sorted((ROOT / "bench").glob("*scenes/*.yaml"))
        assert len(paths) > 20
        for path in paths:
            assert load_scene(path, SCHEMA).name == path.stem

    def test_test_spp_not_filled_in(self, tmp_path):
        # absent, the synthesize parameters stay as they were, so cached photos stay valid
        scene = load_scene(_write(tmp_path / "s.yaml", {"synthetic": {"n_photos": 3}}), SCHEMA)
        assert "test_spp" not in scene.data["synthetic"]
        given = {"synthetic": {"n_photos": 3, "test_spp": 512}}
        assert load_scene(_write(tmp_path / "t.yaml", given), SCHEMA).data["synthetic"] == {
            **scene.data["synthetic"],
            "test_spp": 512,
        }
        with pytest.raises(SceneError, match=r"synthetic/test_spp"):
            load_scene(_write(tmp_path / "u.yaml", {"synthetic": {"test_spp": 0}}), SCHEMA)

    def test_unknown_key_named(self, tmp_path):
        p = _write(tmp_path / "s.yaml", {"synthetic": {"n_photo": 3}})
        with pytest.raises(SceneError, match=r"n_photo.*unexpected"):
            load_scene(p, SCHEMA)

    def test_wrong_type_named(self, tmp_path):
        p = _write(tmp_path / "s.yaml", {"synthetic": {"width": "big"}})
        with pytest.raises(SceneError, match=r"synthetic/width"):
            load_scene(p, SCHEMA)

    def test_number_read_as_text_is_explained(self, tmp_path):
        p = tmp_path / "s.yaml"
        p.write_text("synthetic:\n  n_photos: 3\n  width: 1e2\n")
        hint = r"synthetic/width: .*YAML reads '1e2' as text.*write 100$"
        with pytest.raises(SceneError, match=hint):
            load_scene(p, SCHEMA)
        # text that is no finite number keeps the schema's message alone
        for text in ("big", "nan", "inf"):
            p.write_text(f"synthetic:\n  width: {text}\n")
            with pytest.raises(SceneError, match=rf"'{text}' is not of type 'integer'$"):
                load_scene(p, SCHEMA)

    def test_config_numbers_read_as_text(self):
        config_schema = yaml.safe_load((ROOT / "workflow/schemas/config.schema.yaml").read_text())
        config = yaml.safe_load((ROOT / "config/config.yaml").read_text())
        check_numbers_not_text(config, config_schema, "config.yaml")  # the shipped one passes
        config["inverse"]["smoothness"] = yaml.safe_load("1e-3")
        config["samples"]["border_px"] = yaml.safe_load("2.0e1")
        with pytest.raises(SceneError) as err:
            check_numbers_not_text(config, config_schema, "config.yaml")
        message = str(err.value)
        assert "config.yaml: key inverse/smoothness: " in message and "write 0.001" in message
        assert "samples/border_px" in message and "write 20.0" in message
        # a value that is text in the schema too (visibility.resolution: auto) is no error
        config["inverse"]["smoothness"] = 1e-3
        config["samples"]["border_px"] = 2.0
        config["visibility"]["resolution"] = "1e2"
        check_numbers_not_text(config, config_schema, "config.yaml")

    def test_relative_paths_against_scene_file(self, tmp_path):
        (tmp_path / "pics").mkdir()
        p = _write(tmp_path / "s.yaml", {"photos": "pics", "geometry": {"source": "reconstruct"}})
        scene = load_scene(p, SCHEMA)
        assert scene.resolve(scene.data["photos"]) == (tmp_path / "pics").resolve()

    def test_missing_photo_folder(self, tmp_path):
        p = _write(tmp_path / "s.yaml", {"photos": "nope"})
        with pytest.raises(SceneError, match=r"photos folder .* does not exist"):
            load_scene(p, SCHEMA)

    def test_given_geometry_needs_mesh_and_cameras(self, tmp_path):
        (tmp_path / "pics").mkdir()
        p = _write(tmp_path / "s.yaml", {"photos": "pics", "geometry": {"source": "given"}})
        with pytest.raises(SceneError, match="geometry/mesh, geometry/cameras"):
            load_scene(p, SCHEMA)

    def test_synthetic_excludes_photos(self, tmp_path):
        (tmp_path / "pics").mkdir()
        p = _write(tmp_path / "s.yaml", {"photos": "pics", "synthetic": {}})
        with pytest.raises(SceneError, match="cannot be combined with synthetic"):
            load_scene(p, SCHEMA)

    def test_unsafe_name_key(self, tmp_path):
        p = _write(tmp_path / "s.yaml", {"name": "../../etc", "synthetic": {}})
        with pytest.raises(SceneError, match="safe results folder"):
            load_scene(p, SCHEMA)

    def test_not_a_mapping(self, tmp_path):
        p = tmp_path / "s.yaml"
        p.write_text("- a\n- b\n")
        with pytest.raises(SceneError, match="expected a mapping"):
            load_scene(p, SCHEMA)


class TestFillDefaults:
    def test_nested(self):
        schema = {
            "type": "object",
            "properties": {
                "a": {"type": "object", "default": {}, "properties": {"b": {"default": 3}}}
            },
        }
        assert fill_defaults({}, schema) == {"a": {"b": 3}}
        assert fill_defaults({"a": {"b": 5}}, schema) == {"a": {"b": 5}}


class TestListPhotos:
    def test_shared_stem_is_an_error(self, tmp_path):
        (tmp_path / "a.jpg").write_bytes(b"x")
        (tmp_path / "a.png").write_bytes(b"x")
        with pytest.raises(SceneError, match="share the name"):
            list_photos(tmp_path)

    def test_sorted_and_filtered(self, tmp_path):
        for name in ["b.JPG", "a.png", "notes.txt", ".hidden.jpg"]:
            (tmp_path / name).write_bytes(b"x")
        assert [p.name for p in list_photos(tmp_path)] == ["a.png", "b.JPG"]
