"""Scene files: finding, validating and resolving them.

A scene file (YAML) names a photo folder, an optional mask folder, the photos' encoding and the
geometry, or carries a ``synthetic:`` block from which the workflow renders its own photos with
ground truth. Relative paths in a scene file are resolved against the folder holding the file,
so a scene file can live beside its data anywhere.
"""

from __future__ import annotations

import copy
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jsonschema
import yaml

__all__ = [
    "PHOTO_SUFFIXES",
    "Scene",
    "SceneError",
    "fill_defaults",
    "load_scene",
    "resolve_scene",
    "validate",
]

#: File suffixes taken as photos (case-insensitive).
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".exr", ".hdr", ".pic")

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class SceneError(ValueError):
    """A scene that cannot be used; the message names the file or key."""


@dataclass
class Scene:
    """A validated scene.

    Attributes
    ----------
    name : str
        Names the results folder ``<results>/<name>/``.
    path : Path
        The scene file.
    data : dict
        The validated content, defaults filled in, paths still as written.
    """

    name: str
    path: Path
    data: dict[str, Any] = field(default_factory=dict)

    @property
    def is_synthetic(self) -> bool:
        return self.data.get("synthetic") is not None

    def resolve(self, value: str | None) -> Path | None:
        """Resolve a path from the scene file against the file's folder."""
        if value is None:
            return None
        p = Path(value).expanduser()
        return p if p.is_absolute() else (self.path.parent / p).resolve()

    @property
    def encoding(self) -> str:
        if self.is_synthetic:
            return "srgb" if self.data["synthetic"]["format"] == "png" else "linear"
        return str(self.data["encoding"])

    @property
    def geometry_source(self) -> str:
        return "given" if self.is_synthetic else str(self.data["geometry"]["source"])


def fill_defaults(instance: Any, schema: dict[str, Any]) -> Any:
    """Return a copy of ``instance`` with the schema's ``default`` values filled in, recursively.

    Objects that are absent get their ``default`` if the schema gives one; properties of objects
    that are present get theirs.
    """
    if schema.get("type") == "object" and isinstance(instance, dict):
        out = dict(instance)
        for key, sub in schema.get("properties", {}).items():
            if key not in out and "default" in sub:
                out[key] = copy.deepcopy(sub["default"])
            if key in out:
                out[key] = fill_defaults(out[key], sub)
        return out
    for alt in schema.get("oneOf", []) + schema.get("anyOf", []):
        if alt.get("type") == "object" and isinstance(instance, dict):
            return fill_defaults(instance, alt)
    return instance


def _number_as_text(err: jsonschema.ValidationError) -> str | None:
    """The hint for a number that YAML read as text (``1e-2``: an exponent without a dot)."""
    value_ = err.validator_value
    expected = value_ if isinstance(value_, list) else [value_]
    if err.validator != "type" or not isinstance(err.instance, str):
        return None
    if not {"number", "integer"} & set(expected):
        return None
    try:
        value = float(err.instance)
    except ValueError:
        return None
    if not math.isfinite(value):
        return None
    integer = "number" not in expected and value.is_integer()
    return (
        f"YAML reads {err.instance!r} as text (an exponent needs a dot and a signed exponent, "
        f"as in 1.0e-2); write {int(value) if integer else value!r}"
    )


def _format_error(err: jsonschema.ValidationError, source: str) -> str:
    where = "/".join(str(p) for p in err.absolute_path)
    if err.validator == "additionalProperties" and isinstance(err.instance, dict):
        allowed = sorted(err.schema.get("properties", {}))
        unknown = sorted(str(k) for k in err.instance if k not in allowed)
        keys = ", ".join((f"{where}/{k}" if where else k) for k in unknown)
        return f"{source}: unknown key {keys} was unexpected; allowed here: {', '.join(allowed)}"
    hint = _number_as_text(err)
    message = f"{err.message}: {hint}" if hint else err.message
    return f"{source}: key {where or '(top level)'}: {message}"


def _errors(instance: Any, schema: dict[str, Any]) -> list[jsonschema.ValidationError]:
    """Every schema error of ``instance``, in the order of their keys."""
    validator = jsonschema.Draft202012Validator(schema)
    return sorted(validator.iter_errors(instance), key=lambda e: list(e.absolute_path))


def check_numbers_not_text(instance: Any, schema: dict[str, Any], source: str) -> None:
    """Raise SceneError where the schema wants a number and YAML read one as text.

    PyYAML follows YAML 1.1, which reads ``1e-2`` (no dot) as the string ``"1e-2"``; the
    schema's own message (``'1e-2' is not of type 'number'``) does not say why. Other errors
    are left to the full validation.
    """
    found = [e for e in _errors(instance, schema) if _number_as_text(e)]
    if found:
        raise SceneError("; ".join(_format_error(e, source) for e in found[:5]))


def validate(instance: Any, schema: dict[str, Any], source: str) -> dict[str, Any]:
    """Validate against a JSON schema and fill defaults; raise SceneError naming the key."""
    errors = _errors(instance, schema)
    if errors:
        raise SceneError("; ".join(_format_error(e, source) for e in errors[:5]))
    filled = fill_defaults(instance, schema)
    return dict(filled)


def load_yaml(path: Path) -> Any:
    try:
        text = path.read_text()
    except OSError as err:
        raise SceneError(f"{path}: cannot read: {err}") from err
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise SceneError(f"{path}: not valid YAML: {err}") from err


def resolve_scene(spec: str, scenes_dir: str | Path) -> Path:
    """Find the scene file for a scene name or path.

    Parameters
    ----------
    spec : str
        A scene name (a file ``<scenes_dir>/<spec>.yaml``) or a path to a scene file, which
        must end in ``.yaml`` or ``.yml`` and may then lie anywhere.
    scenes_dir : path
        Folder of named scenes (``config/scenes``).

    Raises
    ------
    SceneError
        If the file does not exist, or ``spec`` is not a path to a YAML file and not a safe
        name (letters, digits, ``_``, ``-`` and ``.``, starting with a letter or digit, no
        ``/``, ``\\`` or ``..``): a name names the results folder.
    """
    scenes_dir = Path(scenes_dir)
    if not isinstance(spec, str) or not spec:
        raise SceneError(f"scene={spec!r} but expected a scene name or a path to a .yaml file")
    if spec.endswith((".yaml", ".yml")):
        path = Path(spec).expanduser().resolve()
        if not path.is_file():
            raise SceneError(f"scene file {spec} does not exist")
        return path
    if not _NAME.fullmatch(spec) or ".." in spec:
        raise SceneError(
            f"scene name {spec!r} is not allowed: a name uses letters, digits, '_', '-' and '.' "
            "(no '/' or '..', since it names the results folder); to use a scene file "
            "elsewhere give its path ending in .yaml"
        )
    path = scenes_dir / f"{spec}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in scenes_dir.glob("*.yaml"))
        raise SceneError(f"no scene named {spec!r} in {scenes_dir}/ (known: {', '.join(known)})")
    return path.resolve()


def load_scene(path: str | Path, schema: dict[str, Any]) -> Scene:
    """Load and validate a scene file.

    The scene's name is its ``name:`` key or else the file's stem; it must be a safe folder
    name, since it names the results folder.
    """
    path = Path(path)
    raw = load_yaml(path)
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise SceneError(f"{path}: expected a mapping of keys, got {type(raw).__name__}")
    data = validate(raw, schema, str(path))
    name = str(data.get("name") or path.stem)
    if not _NAME.fullmatch(name) or ".." in name:
        raise SceneError(f"{path}: scene name {name!r} would not be a safe results folder name")
    synthetic = data.get("synthetic") is not None
    if synthetic:
        clash = [k for k in ("photos", "masks", "geometry", "encoding") if k in raw]
        if clash:
            raise SceneError(
                f"{path}: keys {clash} cannot be combined with synthetic: "
                "a synthetic scene's photos, masks and geometry come from the "
                "generator"
            )
    else:
        if "photos" not in raw:
            raise SceneError(f"{path}: key photos is required (the folder of photos)")
        geometry = data["geometry"]
        if geometry["source"] == "given":
            missing = [k for k in ("mesh", "cameras") if not geometry.get(k)]
            if missing:
                raise SceneError(
                    f"{path}: geometry source 'given' needs key(s) "
                    f"{', '.join('geometry/' + m for m in missing)}"
                )
    scene = Scene(name=name, path=path.resolve(), data=data)
    if not synthetic:
        photos = scene.resolve(data["photos"])
        if photos is None or not photos.is_dir():
            raise SceneError(f"{path}: photos folder {photos} does not exist")
        masks = scene.resolve(data.get("masks"))
        if masks is not None and not masks.is_dir():
            raise SceneError(f"{path}: masks folder {masks} does not exist")
    return scene


def list_photos(folder: Path) -> list[Path]:
    """Photo files in a folder (not recursive), sorted by name; an error if two share a stem."""
    files = sorted(
        p
        for p in folder.iterdir()
        if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES and not p.name.startswith(".")
    )
    stems: dict[str, Path] = {}
    for f in files:
        if f.stem in stems:
            raise SceneError(
                f"{folder}: photos {stems[f.stem].name} and {f.name} share the name "
                f"{f.stem!r}; results are named by it, rename one"
            )
        stems[f.stem] = f
    return files


def find_mask(masks: Path, photo: Path) -> Path | None:
    """The mask of a photo: the same stem, any image suffix (``a.jpg`` -> ``a.png``, ``a.jpg``)."""
    for p in sorted(masks.glob(glob_escape(photo.stem) + ".*")):
        if p.suffix.lower() in PHOTO_SUFFIXES and p.stem == photo.stem:
            return p
    return None


def glob_escape(text: str) -> str:
    return re.sub(r"([\[\]\*\?])", r"[\1]", text)
