"""One self-contained HTML page per scene: what went in, what came out, how well, how long.

The page (``results/<scene>/report/report.html``, rule ``report``) shows

* the photos and their validity masks (thumbnails), and the photos the inventory skipped;
* how the geometry was obtained: the registration summary of structure from motion for
  reconstructed scenes (``sfm/report.json``, ``mesh/report.json``), or that it was given;
* the mesh shaded through one or two of the photos' cameras;
* per photo its estimated environment map (tone-mapped) beside the photo, its re-render under
  that map and their difference (``relight/rerender/<stem>.png``);
* the fitted albedo seen through a camera, and the model relit under light probes (synthetic
  skies by default, plus the files of ``report.probes``) and under a point light, rendered by
  :func:`relight.render.render_image` with the reflectance that ``relight-render`` reads;
* the error tables (``relight/metrics.json``, ``relight/rerender.json``, and for synthetic
  scenes ``evaluation/evaluation.json``) and the per-stage timings of Snakemake's
  ``benchmark:`` files.

Every picture is embedded as a base64 ``data:`` URI, so the file stands alone (mail it, open it
from a USB stick). The pieces are pure functions (:func:`tonemap`, :func:`data_uri`,
:func:`benchmark_rows`, :func:`rmse_rows`, :func:`html_table`, ...); :func:`build_report` reads
the outputs named by a :class:`ReportInputs` and returns the page, and :func:`write_report`
writes it atomically.
"""

from __future__ import annotations

import base64
import copy
import csv
import html
import json
import logging
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from relight.cameras import View
from relight.imageio import atomic_path, read_mask, read_photo
from relight.linearise import linear_to_srgb

__all__ = [
    "ReportInputs",
    "ReportOptions",
    "benchmark_rows",
    "build_report",
    "data_uri",
    "encode_srgb",
    "html_table",
    "inputs_from_results",
    "materials_fact",
    "pick_views",
    "point_light_position",
    "registration_summary",
    "resize_to",
    "rmse_rows",
    "scaled_view",
    "screenshot",
    "shade_normals",
    "sky_probes",
    "tonemap",
    "write_report",
]

log = logging.getLogger(__name__)

GEOMETRY_SOURCES = ("synthetic", "given", "reconstruct")

_CSS = """
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: #1d2330;
       background: #f6f7f9; margin: 0; }
main { max-width: 1120px; margin: 0 auto; padding: 16px 24px 48px; }
h1 { font-size: 26px; margin: 12px 0 4px; }
h2 { font-size: 19px; margin: 32px 0 8px; padding-bottom: 4px; border-bottom: 2px solid #d5dae3; }
h3 { font-size: 15px; margin: 18px 0 6px; }
p.lead { color: #4a5366; margin-top: 0; }
nav.toc { background: #fff; border: 1px solid #d5dae3; border-radius: 6px; padding: 8px 16px;
          display: inline-block; }
nav.toc ol { margin: 4px 0; padding-left: 20px; columns: 2; column-gap: 40px; }
.grid { display: flex; flex-wrap: wrap; gap: 10px; align-items: flex-start; }
figure { margin: 0; width: min-content; background: #fff; border: 1px solid #d5dae3;
         border-radius: 6px; padding: 6px; }
figure img { display: block; image-rendering: auto; }
figcaption { font-size: 12px; color: #4a5366; margin-top: 4px; max-width: 100%; }
.pair { display: flex; gap: 4px; align-items: flex-start; }
table { border-collapse: collapse; background: #fff; margin: 6px 0 12px; font-size: 13px; }
th, td { border: 1px solid #d5dae3; padding: 3px 9px; text-align: right; }
th { background: #eceff4; }
td:first-child, th:first-child { text-align: left; }
tr.total td { font-weight: 600; background: #f2f4f8; }
dl.facts { display: grid; grid-template-columns: max-content auto; gap: 2px 16px; margin: 6px 0; }
dl.facts dt { color: #4a5366; }
dl.facts dd { margin: 0; }
.note { color: #4a5366; font-size: 12px; }
"""


# --------------------------------------------------------------------------------------------
# options and inputs


@dataclass(kw_only=True)
class ReportOptions:
    """What the report shows and at what size.

    Attributes
    ----------
    size : int
        Longest side in pixels of every picture (thumbnails, renders); photos and renders are
        shrunk to it, never enlarged.
    probes : list of str
        Extra light probes, lat-long linear HDR files (.hdr/.exr, world frame, 2:1), under
        which the model is relit beside the default skies.
    sky_probes : int
        How many synthetic sky probes (:func:`sky_probes`, 0 to 3).
    n_views : int
        Cameras the mesh is shown through (1 or more).
    """

    size: int = 256
    probes: list[str] = field(default_factory=list)
    sky_probes: int = 2
    n_views: int = 2

    def __post_init__(self) -> None:
        if not isinstance(self.size, int) or self.size < 16:
            raise ValueError(f"report size={self.size!r} but expected an integer >= 16 (pixels)")
        if not 0 <= self.sky_probes <= 3:
            raise ValueError(f"{self.sky_probes=} but expected 0 to 3")
        if self.n_views < 1:
            raise ValueError(f"{self.n_views=} but expected >= 1")
        self.probes = [str(p) for p in self.probes]


@dataclass(kw_only=True)
class ReportInputs:
    """The outputs of a finished run that the report reads.

    Attributes
    ----------
    scene : str
        Scene name (the page's title).
    geometry : str
        ``synthetic``, ``given`` or ``reconstruct``: where the mesh and cameras came from.
    inventory : Path
        ``inventory.json`` (photo files, skipped photos).
    mesh, cameras : Path
        The mesh and COLMAP camera model every stage read.
    model, visibility, metrics, rerender : Path
        ``relight/model.npz``, ``visibility/visibility.npz``, ``relight/metrics.json``,
        ``relight/rerender.json``.
    masks, envmaps, rerenders : dict of str to Path
        Per photo stem: ``images/<stem>.mask.png``, ``relight/<stem>.exr``,
        ``relight/rerender/<stem>.png``. The stems of ``envmaps`` are the photos shown.
    sfm_report, mesh_report : Path, optional
        ``sfm/report.json`` and ``mesh/report.json`` of reconstructed scenes.
    evaluation : Path, optional
        ``evaluation/evaluation.json`` of synthetic scenes (its ``figures/`` folder beside it).
    benchmarks : Path, optional
        The ``benchmarks/`` folder of Snakemake's ``benchmark:`` files.
    """

    scene: str
    geometry: str
    inventory: Path
    mesh: Path
    cameras: Path
    model: Path
    visibility: Path
    metrics: Path
    rerender: Path
    masks: dict[str, Path]
    envmaps: dict[str, Path]
    rerenders: dict[str, Path]
    sfm_report: Path | None = None
    mesh_report: Path | None = None
    evaluation: Path | None = None
    benchmarks: Path | None = None

    def __post_init__(self) -> None:
        if self.geometry not in GEOMETRY_SOURCES:
            raise ValueError(
                f"geometry={self.geometry!r} but expected one of {', '.join(GEOMETRY_SOURCES)}"
            )
        for name in ("inventory", "mesh", "cameras", "model", "visibility", "metrics", "rerender"):
            setattr(self, name, Path(getattr(self, name)))
        for name in ("sfm_report", "mesh_report", "evaluation", "benchmarks"):
            value = getattr(self, name)
            setattr(self, name, None if value is None else Path(value))
        self.masks = {k: Path(v) for k, v in self.masks.items()}
        self.envmaps = {k: Path(v) for k, v in self.envmaps.items()}
        self.rerenders = {k: Path(v) for k, v in self.rerenders.items()}
        missing = sorted(set(self.envmaps) - set(self.rerenders))
        if missing:
            raise ValueError(f"photos {missing} have an environment map but no re-render")


def inputs_from_results(scene_dir: str | Path) -> ReportInputs:
    """The :class:`ReportInputs` of a finished run, found by the layout of ``docs/conventions.md``.

    The geometry is ``reconstruct`` when ``sfm/report.json`` exists, ``synthetic`` when
    ``synthetic/manifest.json`` does, else ``given``. The photos are those with an
    environment map in ``relight/``.

    Raises
    ------
    ValueError
        If ``scene_dir`` holds no finished run (no ``relight/model.npz``).
    """
    base = Path(scene_dir)
    if not (base / "relight" / "model.npz").is_file():
        raise ValueError(f"{base}: no relight/model.npz, so not a finished run of a scene")
    if (base / "sfm" / "report.json").is_file():
        geometry = "reconstruct"
        mesh, cameras = base / "mesh" / "mesh.ply", base / "sfm" / "cameras"
    else:
        geometry = "synthetic" if (base / "synthetic" / "manifest.json").is_file() else "given"
        mesh, cameras = base / "geometry" / "mesh.ply", base / "geometry" / "cameras"
    inventory = json.loads((base / "inventory.json").read_text())
    stems = [
        e["stem"] for e in inventory["photos"] if (base / "relight" / f"{e['stem']}.exr").is_file()
    ]
    evaluation = base / "evaluation" / "evaluation.json"
    return ReportInputs(
        scene=base.name,
        geometry=geometry,
        inventory=base / "inventory.json",
        mesh=mesh,
        cameras=cameras,
        model=base / "relight" / "model.npz",
        visibility=base / "visibility" / "visibility.npz",
        metrics=base / "relight" / "metrics.json",
        rerender=base / "relight" / "rerender.json",
        masks={s: base / "images" / f"{s}.mask.png" for s in stems},
        envmaps={s: base / "relight" / f"{s}.exr" for s in stems},
        rerenders={s: base / "relight" / "rerender" / f"{s}.png" for s in stems},
        sfm_report=base / "sfm" / "report.json" if geometry == "reconstruct" else None,
        mesh_report=base / "mesh" / "report.json" if geometry == "reconstruct" else None,
        evaluation=evaluation if evaluation.is_file() else None,
        benchmarks=base / "benchmarks",
    )


# --------------------------------------------------------------------------------------------
# pictures


def encode_srgb(image: npt.ArrayLike, exposure: float = 1.0) -> npt.NDArray[np.uint8]:
    """Linear RGB (h, w, 3) times ``exposure``, clipped to [0, 1], as 8-bit sRGB."""
    img = np.nan_to_num(np.asarray(image, dtype=np.float32) * np.float32(exposure))
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image of shape {img.shape} but expected (h, w, 3)")
    return np.round(linear_to_srgb(np.clip(img, 0.0, 1.0)) * 255.0).astype(np.uint8)


def tonemap(image: npt.ArrayLike, key: float = 0.18) -> npt.NDArray[np.uint8]:
    """Tone-map linear HDR (an environment map) to 8-bit sRGB, exposed on its own content.

    Parameters
    ----------
    image : array_like of shape (h, w, 3)
        Linear radiance, any scale (negative, NaN and Inf values count as 0).
    key : float
        Display luminance of the map's log-average luminance.

    Returns
    -------
    ndarray of shape (h, w, 3), uint8

    Notes
    -----
    Reinhard et al.'s global operator: the luminance Y is scaled so that its log-average
    maps to ``key``, then compressed by Y' = Y / (1 + Y); colours keep their ratios. A sun
    thousands of times brighter than the sky stays visible as a white disc while the sky
    keeps its colour. An all-black map stays black.

    References
    ----------
    .. [1] E. Reinhard, M. Stark, P. Shirley, J. Ferwerda, "Photographic tone reproduction for
       digital images", SIGGRAPH 2002.
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image of shape {img.shape} but expected (h, w, 3)")
    img = np.where(np.isfinite(img), np.maximum(img, 0.0), 0.0)
    lum = img @ np.array([0.2126, 0.7152, 0.0722])
    positive = lum > 0
    if not positive.any():
        return np.zeros(img.shape, np.uint8)
    log_mean = math.exp(float(np.mean(np.log(lum[positive] + 1e-12))))
    scaled = lum * (key / log_mean)
    ratio = np.where(positive, (scaled / (1.0 + scaled)) / np.maximum(lum, 1e-300), 0.0)
    return encode_srgb((img * ratio[..., None]).astype(np.float32))


def resize_to(image: np.ndarray, size: int) -> np.ndarray:
    """Shrink an image (h, w, ...) so that its longest side is at most ``size`` (area filter)."""
    h, w = image.shape[:2]
    scale = size / max(h, w)
    if scale >= 1.0:
        return image
    new = (max(1, round(w * scale)), max(1, round(h * scale)))
    return np.asarray(cv2.resize(image, new, interpolation=cv2.INTER_AREA))


def data_uri(image: np.ndarray, fmt: str = "png") -> str:
    """An 8-bit image (h, w) or (h, w, 3) RGB as a base64 ``data:`` URI (``png`` or ``jpeg``)."""
    formats = {"png": (".png", []), "jpeg": (".jpg", [cv2.IMWRITE_JPEG_QUALITY, 88])}
    if fmt not in formats:
        raise ValueError(f"fmt={fmt!r} but expected one of {', '.join(formats)}")
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"image {img.dtype} {img.shape} but expected uint8 (h, w) or (h, w, 3)")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ext, params = formats[fmt]
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {img.shape} image as {fmt}")
    return f"data:image/{fmt};base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def scaled_view(view: View, size: int) -> View:
    """The same camera with its image shrunk so that the longest side is at most ``size``."""
    scale = size / max(view.width, view.height)
    if scale >= 1.0:
        return view
    camera = copy.deepcopy(view.camera)
    camera.rescale(max(1, round(view.width * scale)), max(1, round(view.height * scale)))
    return View(name=view.name, camera=camera, cam_from_world=view.cam_from_world)


def pick_views(views: Sequence[View], k: int) -> list[View]:
    """``k`` cameras spread over the azimuth of their centres about the mesh's centre.

    Parameters
    ----------
    views : sequence of View
    k : int
        How many (fewer when there are fewer views).

    Returns
    -------
    list of View
        Sorted by azimuth about the world z axis, evenly spaced in that order, starting with
        the view of smallest azimuth.
    """
    if not views:
        raise ValueError("no camera to show the mesh through")
    azimuth = np.array([math.atan2(v.centre[1], v.centre[0]) for v in views])
    order = np.argsort(azimuth, kind="stable")
    k = min(k, len(views))
    picks = np.unique(np.floor(np.arange(k) * len(views) / k).astype(int))
    return [views[int(order[i])] for i in picks]


def shade_normals(normals: np.ndarray, coverage: np.ndarray, view: View) -> np.ndarray:
    """Grey shading of rasterised normals: a headlight plus a little light from +z.

    Parameters
    ----------
    normals : ndarray of shape (h, w, 3)
        Interpolated world normals (:func:`relight.render.rasterize` of the vertex normals).
    coverage : ndarray of shape (h, w)
        Fraction of each pixel the mesh covers; uncovered pixels are white.
    view : View

    Returns
    -------
    ndarray of shape (h, w, 3), uint8
    """
    n = normals / np.maximum(np.linalg.norm(normals, axis=2, keepdims=True), 1e-9)
    to_camera = -view.cam_from_world[2, :3]  # from the object towards the camera (-z axis)
    light = 0.75 * np.clip(n @ to_camera, 0, 1) + 0.25 * np.clip(n @ np.array([0, 0, 1.0]), 0, 1)
    grey = 0.08 + 0.85 * light
    cov = np.clip(coverage, 0.0, 1.0)
    value = cov * grey + (1.0 - cov)
    return np.repeat(np.round(value * 255.0).astype(np.uint8)[..., None], 3, axis=2)


def _camera_axes(view: View, target: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors (world frame) from ``target`` to the camera, camera right, camera up."""
    rot = view.cam_from_world[:, :3]
    to_cam = view.centre - target
    to_cam = to_cam / max(float(np.linalg.norm(to_cam)), 1e-12)
    return to_cam, rot[0], -rot[1]


def sky_probes(height: int, view: View, target: np.ndarray, count: int = 2) -> list[tuple]:
    """Synthetic sky probes lit relative to a camera, so that the lit side faces it.

    Parameters
    ----------
    height : int
        Lat-long height of each map (width twice it).
    view : View
        The camera the relit images are rendered through.
    target : ndarray of shape (3,)
        The object's centre.
    count : int
        How many probes, 0 to 3: a high sun to the camera's left, a low sun behind the
        object to its right (back light), an overcast sky (sun below the horizon).

    Returns
    -------
    list of (str, ndarray of shape (height, 2 height, 3))
        Name and map, from :func:`relight.synthetic.sky_envmap`, world frame (+z up).
    """
    from relight.synthetic import sky_envmap

    to_cam, right, _ = _camera_axes(view, target)
    horiz = np.array([to_cam[0], to_cam[1], 0.0])
    if np.linalg.norm(horiz) < 1e-6:  # camera straight above: use its right axis
        horiz = np.array([right[1], -right[0], 0.0])
    horiz /= np.linalg.norm(horiz)
    side = np.cross(np.array([0.0, 0.0, 1.0]), horiz)  # to the camera's left seen from it

    def sun(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
        a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
        d = math.cos(e) * (math.cos(a) * horiz + math.sin(a) * side)
        return np.asarray(d + math.sin(e) * np.array([0.0, 0.0, 1.0]))

    probes = [
        ("sky, sun 45° high, front left", sky_envmap(height, sun(50.0, 45.0))),
        ("sky, sun 12° high, behind right", sky_envmap(height, sun(-150.0, 12.0))),
        ("overcast sky", sky_envmap(height, sun(0.0, -60.0), sun_radiance=0.0)),
    ]
    return probes[:count]


def point_light_position(view: View, target: np.ndarray) -> np.ndarray:
    """A point light above and to the left of the camera, as far from the object as it."""
    to_cam, right, up = _camera_axes(view, target)
    distance = float(np.linalg.norm(view.centre - target))
    d = to_cam + 0.7 * up - 0.5 * right
    return np.asarray(target + distance * d / np.linalg.norm(d))


def _exposure(image: np.ndarray, coverage: np.ndarray, level: float = 0.85) -> float:
    """Scale putting the 99th percentile of the covered pixels' brightest channel at ``level``."""
    covered = image[coverage > 0.5]
    if covered.size == 0:
        return 1.0
    top = float(np.percentile(covered.max(axis=1), 99.0))
    return level / top if top > 0 else 1.0


def _read_probe(path: str | Path) -> np.ndarray:
    photo = read_photo(path)
    if not photo.is_float:
        raise ValueError(f"{path}: a light probe (report.probes) must be linear HDR (.hdr/.exr)")
    pixels = photo.pixels
    if pixels.shape[1] != 2 * pixels.shape[0]:
        raise ValueError(
            f"{path}: a light probe (report.probes) must be a 2:1 lat-long map but is "
            f"{pixels.shape[1]} x {pixels.shape[0]}"
        )
    return np.asarray(pixels)


def _photo_thumbnail(entry: dict[str, Any], size: int) -> np.ndarray:
    photo = read_photo(entry["path"])
    small = resize_to(photo.pixels, size)
    if photo.is_float:
        return tonemap(small)
    return np.round(np.clip(small, 0.0, 1.0) * 255.0).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# tables


def _fmt(value: Any, digits: int = 4) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "–"
        if math.isinf(value):
            return "∞" if value > 0 else "−∞"
        return f"{value:.{digits}g}"
    return str(value)


def html_table(
    headers: Sequence[str],
    rows: Iterable[Sequence[Any]],
    *,
    table_id: str | None = None,
    total: Sequence[Any] | None = None,
) -> str:
    """An HTML table; float cells show 4 significant digits and keep the exact value.

    Each number cell carries its exact value in a ``data-value`` attribute (``repr`` of the
    float), so that the page can be checked against the JSON it came from.
    """

    def cell(value: Any, tag: str = "td") -> str:
        exact = ""
        if isinstance(value, float | int) and not isinstance(value, bool):
            exact = f' data-value="{value!r}"'
        return f"<{tag}{exact}>{html.escape(_fmt(value))}</{tag}>"

    attr = f' id="{html.escape(table_id)}"' if table_id else ""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = ["<tr>" + "".join(cell(v) for v in row) + "</tr>" for row in rows]
    if total is not None:
        body.append('<tr class="total">' + "".join(cell(v) for v in total) + "</tr>")
    return f"<table{attr}><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def rmse_rows(metrics: dict[str, Any], rerender: dict[str, Any] | None) -> list[list[Any]]:
    """Per photo: name, fit RMSE (R, G, B, mean; metrics.json) and re-render errors.

    Parameters
    ----------
    metrics : dict
        ``relight/metrics.json``: ``photos[name]["rmse"]`` (3 channels) and ``rmse_mean``.
    rerender : dict, optional
        ``relight/rerender.json``: ``photos[name]`` with ``rmse_linear``, ``rmse_srgb``,
        ``psnr_h``.

    Returns
    -------
    list of rows
        ``[name, rmse_r, rmse_g, rmse_b, rmse_mean, rerender_rmse_linear, rerender_rmse_srgb,
        rerender_psnr_h]`` (None where the re-render has no entry), in metrics.json's order.
    """
    photos = metrics.get("photos")
    if not isinstance(photos, dict):
        raise ValueError("metrics.json has no 'photos' table (photo name -> rmse)")
    again = (rerender or {}).get("photos", {})
    rows = []
    for name, entry in photos.items():
        rmse = entry.get("rmse")
        if not isinstance(rmse, list) or len(rmse) != 3:
            raise ValueError(f"metrics.json photos[{name!r}].rmse={rmse!r} but expected 3 values")
        other = again.get(name, {})
        rows.append(
            [
                name,
                *(float(v) for v in rmse),
                float(entry.get("rmse_mean", float(np.mean(rmse)))),
                other.get("rmse_linear"),
                other.get("rmse_srgb"),
                other.get("psnr_h"),
            ]
        )
    return rows


def benchmark_rows(folder: str | Path, exclude: Iterable[str] = ()) -> list[list[Any]]:
    """Per stage the jobs, total and longest wall time and peak memory of its benchmark files.

    Parameters
    ----------
    folder : path
        ``benchmarks/``: ``<rule>.tsv`` for rules run once per scene, ``<rule>/<photo>.tsv``
        for per-photo rules (Snakemake's ``benchmark:`` files, columns ``s``, ``max_rss`` in
        MB, ...).
    exclude : iterable of str
        Stage names to leave out (the report's own benchmark).

    Returns
    -------
    list of rows
        ``[stage, jobs, total_s, longest_s, max_rss_mb]`` sorted by the files' modification
        time (roughly the order the stages ran in). A file that cannot be parsed is skipped
        with a warning.
    """
    folder = Path(folder)
    skip = set(exclude)
    groups: dict[str, list[tuple[float, float, float]]] = {}
    for path in sorted(folder.rglob("*.tsv")):
        rel = path.relative_to(folder)
        stage = rel.stem if len(rel.parts) == 1 else f"{rel.parts[0]} (per photo)"
        if stage in skip or rel.parts[0] in skip:
            continue
        try:
            with open(path, newline="") as fh:
                records = list(csv.DictReader(fh, delimiter="\t"))
            seconds = max(float(r["s"]) for r in records)
            rss = max(_number(r.get("max_rss")) for r in records)
        except (OSError, KeyError, ValueError) as err:
            log.warning("%s: not a Snakemake benchmark file (%s); left out", path, err)
            continue
        groups.setdefault(stage, []).append((path.stat().st_mtime, seconds, rss))
    rows = []
    for stage, items in sorted(groups.items(), key=lambda kv: min(i[0] for i in kv[1])):
        secs = [i[1] for i in items]
        rss_values = [i[2] for i in items if not math.isnan(i[2])]
        rows.append(
            [
                stage,
                len(items),
                round(sum(secs), 2),
                round(max(secs), 2),
                round(max(rss_values), 1) if rss_values else None,
            ]
        )
    return rows


def _number(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "", "-", "NA") else math.nan
    except ValueError:
        return math.nan


# --------------------------------------------------------------------------------------------
# the page


def _figure(uri: str, caption: str, width: int | None = None, alt: str = "") -> str:
    size = f' width="{width}"' if width else ""
    return (
        f'<figure><img src="{uri}" alt="{html.escape(alt or caption)}"{size}>'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
    )


def materials_fact(metrics: dict[str, Any]) -> Any:
    """The number of materials, and how many of them are pure specular ones (vertex_specular)."""
    n = metrics.get("n_materials")
    lobes = (metrics.get("vertex_specular") or {}).get("lobes") or []
    if n is None or not lobes:
        return n
    names = metrics.get("basis") or []
    which = ", ".join(str(names[b]) if b < len(names) else str(b) for b in lobes)
    return f"{n} ({len(lobes)} of them pure specular: {which})"


def _facts(items: Sequence[tuple[str, Any]]) -> str:
    rows = "".join(f"<dt>{html.escape(k)}</dt><dd>{html.escape(_fmt(v))}</dd>" for k, v in items)
    return f'<dl class="facts">{rows}</dl>'


def _read_json(path: Path | None) -> dict[str, Any] | None:
    if path is None or not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return data


def _photo_section(inputs: ReportInputs, inventory: dict[str, Any], size: int) -> str:
    entries = {e["stem"]: e for e in inventory.get("photos", [])}
    thumb = max(64, size // 2)
    figs = []
    for stem in inputs.envmaps:
        if stem not in entries:
            raise ValueError(f"{inputs.inventory}: no photo with stem {stem!r}")
        photo = _photo_thumbnail(entries[stem], thumb)
        parts = [f'<img src="{data_uri(photo, "jpeg")}" alt="photo {html.escape(stem)}">']
        mask_path = inputs.masks.get(stem)
        if mask_path is not None and mask_path.is_file():
            mask = read_mask(mask_path)
            small = resize_to(mask.astype(np.uint8) * 255, thumb)
            parts.append(f'<img src="{data_uri(small)}" alt="validity mask {html.escape(stem)}">')
        figs.append(
            f'<figure><div class="pair">{"".join(parts)}</div>'
            f"<figcaption>{html.escape(entries[stem]['name'])}</figcaption></figure>"
        )
    out = [
        '<p class="note">Each photo beside its validity mask (white: pixels the fit used; '
        "black: background, overexposed or invalid).</p>",
        f'<div class="grid">{"".join(figs)}</div>',
    ]
    skipped = inventory.get("skipped", [])
    if skipped:
        rows = [[s.get("name", s.get("path", "?")), s.get("reason", "")] for s in skipped]
        out.append("<h3>Skipped photos</h3>" + html_table(["photo", "reason"], rows))
    return "".join(out)


def registration_summary(
    geometry: str, sfm: dict[str, Any] | None = None, mesh_report: dict[str, Any] | None = None
) -> tuple[str, list[tuple[str, Any]], list[str]]:
    """What the report says about where the geometry came from.

    Parameters
    ----------
    geometry : str
        ``synthetic``, ``given`` or ``reconstruct``.
    sfm : dict, optional
        ``sfm/report.json`` (reconstructed scenes): ``registered``, ``unregistered``,
        ``n_photos`` (or ``n_photos_given``), ``mean_reprojection_error``, ``n_points``, ...
    mesh_report : dict, optional
        ``mesh/report.json``; its ``summary`` adds the dense views and point counts.

    Returns
    -------
    lead : str
        One sentence: reconstructed, or given (and so no registration ran).
    facts : list of (str, value)
        Registration figures (empty for given geometry).
    unregistered : list of str
        Photos structure from motion left out.
    """
    if geometry not in GEOMETRY_SOURCES:
        raise ValueError(f"{geometry=} but expected one of {', '.join(GEOMETRY_SOURCES)}")
    if geometry == "synthetic":
        lead = (
            "Synthetic scene: the mesh and the cameras are the generator's ground truth "
            "(given geometry); no registration ran."
        )
        return lead, [], []
    if geometry == "given":
        lead = (
            "Given geometry: the scene file names the mesh and the COLMAP cameras; no "
            "registration ran."
        )
        return lead, [], []
    lead = "Reconstructed geometry: structure from motion, dense matching, meshing."
    if sfm is None:
        return lead + " The registration report (sfm/report.json) is missing.", [], []
    registered = sfm.get("registered", [])
    unregistered = list(sfm.get("unregistered", []))
    n_given = sfm.get("n_photos_given", sfm.get("n_photos", len(registered) + len(unregistered)))
    facts: list[tuple[str, Any]] = [
        ("photos given", n_given),
        ("photos registered", len(registered)),
        ("mean reprojection error (px)", sfm.get("mean_reprojection_error")),
        ("sparse points", sfm.get("n_points")),
        ("mean track length", sfm.get("mean_track_length")),
        ("matcher", sfm.get("matcher")),
        ("pairs verified", sfm.get("n_verified_pairs")),
    ]
    summary = (mesh_report or {}).get("summary", {})
    for key, label in (
        ("dense_views", "dense views"),
        ("fused_points", "fused points"),
        ("poisson_vertices", "Poisson vertices"),
    ):
        if key in summary:
            facts.append((label, summary[key]))
    return lead, facts, unregistered


def _geometry_section(inputs: ReportInputs, mesh: Any, n_cameras: int) -> str:
    lead, facts, unregistered = registration_summary(
        inputs.geometry, _read_json(inputs.sfm_report), _read_json(inputs.mesh_report)
    )
    facts += [
        ("mesh", str(inputs.mesh)),
        ("vertices", mesh.n_vertices),
        ("faces", len(mesh.faces)),
        ("cameras", n_cameras),
    ]
    out = [f"<p>{html.escape(lead)}</p>", _facts(facts)]
    if unregistered:
        out.append(
            f'<p class="note">Not registered ({len(unregistered)}): '
            f"{html.escape(', '.join(unregistered))}</p>"
        )
    return "".join(out)


def _lighting_section(
    inputs: ReportInputs, rerender: dict[str, Any] | None, entries: dict[str, Any], size: int
) -> str:
    from relight.imageio import read_exr

    again = (rerender or {}).get("photos", {})
    height = max(32, round(0.4 * size))
    figs = []
    for stem, env_path in inputs.envmaps.items():
        name = entries.get(stem, {}).get("name", stem)
        env = tonemap(resize_to(read_exr(env_path), 2 * height))
        fig = read_photo(inputs.rerenders[stem]).pixels
        new_size = (round(fig.shape[1] * height / fig.shape[0]), height)
        small = np.asarray(cv2.resize(fig, new_size, interpolation=cv2.INTER_AREA))
        fig_u8 = np.round(np.clip(small, 0, 1) * 255).astype(np.uint8)
        err = again.get(name, {})
        caption = f"{name}: photo | re-render | 4 x difference; estimated light"
        if err.get("rmse_srgb") is not None:
            caption += (
                f" (re-render RMSE {_fmt(err['rmse_linear'])} linear, "
                f"{_fmt(err['rmse_srgb'])} sRGB)"
            )
        figs.append(
            f'<figure><div class="pair"><img src="{data_uri(fig_u8, "jpeg")}" '
            f'alt="re-render {html.escape(stem)}"><img src="{data_uri(env)}" '
            f'alt="environment map {html.escape(stem)}" class="envmap"></div>'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>"
        )
    return (
        '<p class="note">Each photo re-rendered with the fitted reflectance under its own '
        "estimated lighting, and that lighting as a lat-long map (world frame, +z up at the top, "
        "tone-mapped per map). Lights and albedo share one unknown scale (the gauge), so the "
        "maps are relative.</p>"
        f'<div class="grid">{"".join(figs)}</div>'
    )


@dataclass
class _Pictures:
    mesh: Any
    n_cameras: int
    geometry: list[tuple[str, np.ndarray]]
    relit: list[tuple[str, np.ndarray]]


def _render_pictures(inputs: ReportInputs, options: ReportOptions) -> _Pictures:
    """Mesh views, the albedo and the relit images (the expensive part of the report)."""
    from relight.cameras import read_colmap_model
    from relight.cli import load_materials
    from relight.mesh import load_mesh
    from relight.raycast import RayCaster
    from relight.render import rasterize, render_image
    from relight.visibility import Visibility

    user_probes = [(Path(p).name, _read_probe(p)) for p in options.probes]  # fail early
    mesh = load_mesh(inputs.mesh)
    views = read_colmap_model(inputs.cameras)
    if not views:
        raise ValueError(f"{inputs.cameras}: no camera")
    shown = [v for v in views if Path(v.name).stem in inputs.envmaps] or list(views)
    picks = [scaled_view(v, options.size) for v in pick_views(shown, options.n_views)]
    caster = RayCaster(mesh.vertices, mesh.faces)
    geometry = []
    for view in picks:
        normals, coverage = rasterize(mesh, view, mesh.normals, caster, supersample=2)
        geometry.append(
            (f"mesh through the camera of {view.name}", shade_normals(normals, coverage, view))
        )

    basis, weights = load_materials(inputs.model, mesh.n_vertices, mesh.faces)
    vis = Visibility.load(inputs.visibility)
    view = picks[0]
    target = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    albedo, _ = rasterize(mesh, view, weights[:, 0, :], caster)
    relit: list[tuple[str, np.ndarray]] = [
        (f"albedo (linear diffuse weight) through {view.name}", encode_srgb(albedo)),
    ]
    probes = sky_probes(64, view, target, options.sky_probes)
    probes += user_probes
    for name, env in probes:
        image, cov, _ = render_image(
            mesh,
            view,
            weights,
            basis,
            envmap=env,
            visibility=vis,
            resolution=vis.resolution,
            caster=caster,
        )
        picture = encode_srgb(image, _exposure(image, cov))
        width = picture.shape[1]
        probe = cv2.resize(
            tonemap(resize_to(env, width)), (width, width // 2), interpolation=cv2.INTER_AREA
        )
        relit.append((f"relit: {name}", np.concatenate([picture, probe], axis=0)))
    position = point_light_position(view, target)
    distance = float(np.linalg.norm(position - target))
    image, cov, _ = render_image(
        mesh, view, weights, basis, point_light=position, intensity=distance**2, caster=caster
    )
    relit.append(
        ("relit: point light above left of the camera", encode_srgb(image, _exposure(image, cov)))
    )
    return _Pictures(mesh=mesh, n_cameras=len(views), geometry=geometry, relit=relit)


def _errors_section(metrics: dict[str, Any], rerender: dict[str, Any] | None) -> str:
    rows = rmse_rows(metrics, rerender)
    headers = [
        "photo",
        "fit RMSE R",
        "fit RMSE G",
        "fit RMSE B",
        "fit RMSE mean",
        "re-render RMSE linear",
        "re-render RMSE sRGB",
        "re-render PSNR-H (dB)",
    ]
    total = None
    if rerender is not None:
        total = [
            "mean",
            None,
            None,
            None,
            metrics.get("rmse_mean"),
            rerender.get("rmse_linear_mean"),
            rerender.get("rmse_srgb_mean"),
            rerender.get("psnr_h_mean"),
        ]
    facts: list[tuple[str, Any]] = [
        ("iterations", metrics.get("iterations")),
        ("converged", metrics.get("converged")),
        ("samples", metrics.get("n_samples")),
        ("vertices observed", metrics.get("n_observed_vertices")),
        ("materials", materials_fact(metrics)),
        ("basis", ", ".join(metrics.get("basis", []))),
        ("light map", f"{metrics.get('resolution')} x {metrics.get('resolution')} octahedral"),
    ]
    left_out = metrics.get("photos_left_out") or []
    out = [
        _facts(facts),
        '<p class="note">Fit RMSE: the inverse renderer\'s samples (relight/metrics.json, '
        f"{html.escape(str(metrics.get('rmse_units', 'linear radiance')))}). Re-render: the "
        "photo's masked pixels against the re-render (relight/rerender.json).</p>",
        html_table(headers, rows, table_id="rmse", total=total),
    ]
    if left_out:
        out.append(f'<p class="note">Left out of the fit: {html.escape(str(left_out))}</p>')
    return "".join(out)


def _evaluation_section(evaluation: dict[str, Any], figures: Path, size: int) -> str:
    out = [
        '<p class="note">Against the synthetic ground truth (evaluation/evaluation.json), after '
        "a per-channel least-squares scale (Stanford-ORB's protocol). <em>truth</em> is the "
        "true reflectance through the same renderer: the forward model's ceiling.</p>"
    ]
    relit = evaluation.get("relit", {})
    rows = []
    for who in ("model", "truth"):
        for key in ("psnr_h", "psnr_l"):
            s = relit.get(who, {}).get(key)
            if s:
                rows.append(
                    [
                        f"{who} {key.replace('_', '-').upper()} (dB)",
                        s.get("median"),
                        s.get("mean"),
                        s.get("worst"),
                    ]
                )
    light = evaluation.get("light", {})
    for key, label in (
        ("direction_error_deg", "light direction error (°)"),
        ("irradiance_error", "irradiance error (scale-invariant)"),
    ):
        s = light.get(key) or {}
        if s:
            rows.append([label, s.get("median"), s.get("mean"), s.get("worst")])
    if rows:
        out.append(
            html_table(
                ["held-out relighting / lighting", "median", "mean", "worst"],
                rows,
                table_id="evaluation",
            )
        )
    albedo = evaluation.get("albedo")
    if albedo:
        facts = [("albedo PSNR, observed vertices (dB)", albedo.get("psnr"))]
        if albedo.get("images"):
            facts.append(("albedo PSNR, held-out images (dB)", albedo["images"].get("psnr")))
        out.append(_facts(facts))
    tests = evaluation.get("test_photos", [])
    if tests:
        rows = [
            [
                t["name"],
                (t.get("model") or {}).get("psnr_h"),
                (t.get("model") or {}).get("psnr_l"),
                (t.get("truth") or {}).get("psnr_h"),
                (t.get("truth") or {}).get("psnr_l"),
            ]
            for t in tests
        ]
        out.append(
            html_table(
                ["held-out photo", "model PSNR-H", "model PSNR-L", "truth PSNR-H", "truth PSNR-L"],
                rows,
            )
        )
        figs = []
        for t in tests:
            path = figures / f"{Path(t['name']).stem}.png"
            if path.is_file():
                img = read_photo(path).pixels
                u8 = np.round(np.clip(resize_to(img, 3 * size), 0, 1) * 255).astype(np.uint8)
                figs.append(
                    _figure(data_uri(u8, "jpeg"), f"{t['name']}: photo | model relit | truth relit")
                )
        if figs:
            out.append(f'<div class="grid">{"".join(figs)}</div>')
    for item in evaluation.get("skipped", []):
        out.append(f'<p class="note">Skipped: {html.escape(str(item))}</p>')
    return "".join(out)


def build_report(inputs: ReportInputs, options: ReportOptions | None = None) -> str:
    """Read a finished run's outputs and return the report as one self-contained HTML page.

    Parameters
    ----------
    inputs : ReportInputs
    options : ReportOptions, optional

    Returns
    -------
    str
        The page: UTF-8 HTML5 with a small style sheet, a table of contents, and every image
        a base64 ``data:`` URI.

    Raises
    ------
    ValueError
        If an input is missing or unreadable; the message names the file.
    """
    options = options or ReportOptions()
    start = time.perf_counter()
    for name in ("inventory", "mesh", "model", "visibility", "metrics"):
        path = getattr(inputs, name)
        if not path.exists():
            raise ValueError(f"report input {name} {path} does not exist")
    inventory = _read_json(inputs.inventory) or {}
    entries = {e["stem"]: e for e in inventory.get("photos", [])}
    metrics = _read_json(inputs.metrics) or {}
    rerender = _read_json(inputs.rerender)
    evaluation = _read_json(inputs.evaluation)
    pictures = _render_pictures(inputs, options)
    mesh, geometry, relit = pictures.mesh, pictures.geometry, pictures.relit
    size = options.size

    sections: list[tuple[str, str, str]] = [
        (
            "photos",
            f"Photos and masks ({len(inputs.envmaps)})",
            _photo_section(inputs, inventory, size),
        ),
        (
            "geometry",
            "Geometry and registration",
            _geometry_section(inputs, mesh, pictures.n_cameras)
            + '<div class="grid">'
            + "".join(_figure(data_uri(img), cap) for cap, img in geometry)
            + "</div>",
        ),
        (
            "lighting",
            "Estimated lighting and re-renders",
            _lighting_section(inputs, rerender, entries, size),
        ),
        (
            "relit",
            "Albedo and relit model",
            '<p class="note">The fitted reflectance through one camera: its diffuse albedo, and '
            "the model relit by <code>relight.render</code> (the <code>relight-render</code> code "
            "path) under light probes (shown under each image, tone-mapped) and a point light. "
            "Each relit image is exposed on its own (99th percentile of the object at 0.85).</p>"
            '<div class="grid">'
            + "".join(_figure(data_uri(img), cap) for cap, img in relit)
            + "</div>",
        ),
        ("errors", "Errors of the fit", _errors_section(metrics, rerender)),
    ]
    if evaluation is not None and inputs.evaluation is not None:
        sections.append(
            (
                "evaluation",
                "Evaluation against the ground truth",
                _evaluation_section(evaluation, inputs.evaluation.parent / "figures", size),
            )
        )
    timings = benchmark_rows(inputs.benchmarks, exclude=("report",)) if inputs.benchmarks else []
    if timings:
        total = [
            "total",
            sum(r[1] for r in timings),
            round(sum(r[2] for r in timings), 2),
            None,
            None,
        ]
        body = (
            '<p class="note">Wall time and peak memory of every job, from Snakemake\'s '
            "<code>benchmark:</code> files (benchmarks/); per-photo stages sum their jobs, "
            "which may have run in parallel.</p>"
            + html_table(
                ["stage", "jobs", "total (s)", "longest job (s)", "peak RSS (MB)"],
                timings,
                table_id="timings",
                total=total,
            )
        )
    else:
        body = '<p class="note">No benchmark files found.</p>'
    sections.append(("timings", "Timings per stage", body))

    toc = "".join(
        f'<li><a href="#{sid}">{html.escape(title)}</a></li>' for sid, title, _ in sections
    )
    lead = (
        f"{len(inputs.envmaps)} photos, {mesh.n_vertices} vertices, {inputs.geometry} "
        f"geometry. Fit RMSE {_fmt(metrics.get('rmse_mean'))} (linear)"
    )
    if rerender is not None:
        lead += f", re-render RMSE {_fmt(rerender.get('rmse_srgb_mean'))} (sRGB)"
    lead += "."
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>relight report: {html.escape(inputs.scene)}</title>",
        f"<style>{_CSS}</style></head><body><main>",
        f"<h1>relight report: {html.escape(inputs.scene)}</h1>",
        f'<p class="lead">{html.escape(lead)}</p>',
        f'<nav class="toc"><strong>Contents</strong><ol>{toc}</ol></nav>',
    ]
    for sid, title, body in sections:
        parts.append(f'<section id="{sid}"><h2>{html.escape(title)}</h2>{body}</section>')
    parts.append("</main></body></html>\n")
    log.info("report of %s built in %.1f s", inputs.scene, time.perf_counter() - start)
    return "\n".join(parts)


def write_report(
    inputs: ReportInputs, out: str | Path, options: ReportOptions | None = None
) -> Path:
    """Build the report (:func:`build_report`) and write it to ``out`` atomically."""
    page = build_report(inputs, options)
    with atomic_path(out) as tmp:
        Path(tmp).write_text(page, encoding="utf-8")
    log.info("wrote %s (%.1f MB)", out, len(page) / 1e6)
    return Path(out)


def screenshot(
    page: str | Path,
    out: str | Path,
    *,
    width: int = 1200,
    height: int = 3000,
    browser: str = "chromium",
    timeout: float = 120.0,
) -> Path:
    """Render an HTML file with headless Chromium and save a PNG of its top ``width`` x ``height``.

    Runs ``chromium --headless --no-sandbox --screenshot=OUT --window-size=W,H file://PAGE``
    (``--no-sandbox`` because CI runs as root). Debian's package is ``chromium``.

    Raises
    ------
    ValueError
        If the page does not exist, the browser is not installed, or it wrote no screenshot
        (its output is quoted).
    """
    import shutil
    import subprocess
    import tempfile

    page = Path(page).resolve()
    if not page.is_file():
        raise ValueError(f"{page}: no such HTML file to screenshot")
    exe = shutil.which(browser)
    if exe is None:
        raise ValueError(
            f"{browser!r} is not installed (Debian: apt-get install chromium, or `make system`)"
        )
    with tempfile.TemporaryDirectory() as profile, atomic_path(out) as tmp:
        cmd = [
            exe,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            f"--user-data-dir={profile}",
            f"--screenshot={tmp}",
            f"--window-size={width},{height}",
            page.as_uri(),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
        if proc.returncode != 0 or Path(tmp).stat().st_size == 0:
            raise ValueError(
                f"{browser} wrote no screenshot of {page} (exit {proc.returncode}): "
                f"{proc.stderr[-2000:]}"
            )
    return Path(out)
