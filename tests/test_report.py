"""The scene report (relight.report, rule report): its kernels, and the tiny run's page."""

from __future__ import annotations

import base64
import json
import math
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from relight import sphere
from relight.cameras import pinhole_view
from relight.imageio import write_exr, write_png
from relight.report import (
    ReportInputs,
    ReportOptions,
    benchmark_rows,
    build_report,
    data_uri,
    encode_srgb,
    html_table,
    inputs_from_results,
    materials_fact,
    pick_views,
    point_light_position,
    registration_summary,
    resize_to,
    rmse_rows,
    scaled_view,
    screenshot,
    sky_probes,
    tonemap,
)

VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source",
        "track", "wbr"}  # fmt: skip


class PageParser(HTMLParser):
    """Checks that every element is closed in order, and collects images and table cells."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.stack: list[str] = []
        self.errors: list[str] = []
        self.doctype = False
        self.images: list[dict[str, str]] = []
        self.tables: dict[str, list[list[tuple[str, str | None]]]] = {}
        self._table: str | None = None
        self._cell: list | None = None
        self.text: list[str] = []

    def handle_decl(self, decl: str) -> None:
        self.doctype = self.doctype or decl.lower() == "doctype html"

    def handle_starttag(self, tag: str, attrs: list) -> None:
        a = dict(attrs)
        if tag == "img":
            self.images.append(a)
        if tag == "table":
            self._table = a.get("id") or f"table{len(self.tables)}"
            self.tables[self._table] = []
        if tag == "tr" and self._table is not None:
            self.tables[self._table].append([])
        if tag in ("td", "th") and self._table is not None:
            self._cell = ["", a.get("data-value")]
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag: str) -> None:
        if tag in VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
            return
        self.stack.pop()
        if tag in ("td", "th") and self._cell is not None and self._table is not None:
            self.tables[self._table][-1].append((self._cell[0], self._cell[1]))
            self._cell = None
        if tag == "table":
            self._table = None

    def handle_data(self, data: str) -> None:
        self.text.append(data)
        if self._cell is not None:
            self._cell[0] += data


def parse(page: str) -> PageParser:
    parser = PageParser()
    parser.feed(page)
    parser.close()
    return parser


def decode_uri(uri: str) -> np.ndarray:
    head, payload = uri.split(",", 1)
    assert head in ("data:image/png;base64", "data:image/jpeg;base64"), head
    img = cv2.imdecode(np.frombuffer(base64.b64decode(payload), np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None
    return img


def camera(centre, target=(0.0, 0.0, 0.0), size=(64, 48)):
    """A pinhole camera at ``centre`` looking at ``target`` with +z roughly up in the image."""
    centre, target = np.asarray(centre, float), np.asarray(target, float)
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])
    pose = np.concatenate([rot, (-rot @ centre)[:, None]], 1)
    return pinhole_view("cam.png", width=size[0], height=size[1], focal=50.0, cam_from_world=pose)


# --------------------------------------------------------------------------------------------
# kernels


class TestTonemap:
    def test_shape_dtype_and_black(self):
        out = tonemap(np.zeros((8, 16, 3)))
        assert out.shape == (8, 16, 3) and out.dtype == np.uint8
        assert not out.any()

    def test_exposure_invariant(self):
        rng = np.random.default_rng(0)
        env = rng.uniform(0.01, 2.0, (16, 32, 3))
        assert np.array_equal(tonemap(env), tonemap(37.0 * env))

    def test_sun_does_not_blind_the_sky(self):
        env = np.tile(np.array([0.2, 0.4, 0.9]), (32, 64, 1))
        env[4, 10] = 5000.0
        out = tonemap(env)
        assert out[4, 10].min() >= 250  # the sun is white
        sky = out[20, 40]
        assert 40 < sky[2] < 250 and sky[2] > sky[0]  # the sky keeps its colour, blue

    def test_monotone_in_brightness(self):
        env = np.linspace(0.0, 10.0, 64)[None, :, None].repeat(3, 2).repeat(2, 0)
        grey = tonemap(env)[0, :, 1].astype(int)
        assert np.all(np.diff(grey) >= 0) and grey[-1] > grey[1]

    def test_nan_and_negative_count_as_zero(self):
        env = np.ones((4, 8, 3))
        env[0, 0] = np.nan
        env[0, 1] = -5.0
        out = tonemap(env)
        assert not out[0, :2].any()

    def test_bad_shape(self):
        with pytest.raises(ValueError, match=r"expected \(h, w, 3\)"):
            tonemap(np.zeros((4, 8)))


class TestEncodeSrgb:
    def test_values_by_hand(self):
        img = np.array([[[0.0, 0.5, 1.0], [2.0, -1.0, 0.0031308]]], np.float32)
        out = encode_srgb(img)
        # sRGB(0.5) = 1.055 * 0.5^(1/2.4) - 0.055 = 0.7354 -> 188; 12.92 * 0.0031308 -> 10
        assert out.tolist() == [[[0, 188, 255], [255, 0, 10]]]

    def test_exposure(self):
        img = np.full((2, 2, 3), 0.25, np.float32)
        assert np.array_equal(encode_srgb(img, 2.0), encode_srgb(img * 2))


class TestDataUri:
    def test_png_round_trip(self):
        rng = np.random.default_rng(1)
        img = rng.integers(0, 256, (12, 20, 3), dtype=np.uint8)
        uri = data_uri(img)
        assert uri.startswith("data:image/png;base64,")
        back = cv2.cvtColor(decode_uri(uri), cv2.COLOR_BGR2RGB)
        assert np.array_equal(back, img)

    def test_grey_and_jpeg(self):
        grey = np.zeros((8, 8), np.uint8)
        grey[:, 4:] = 255
        assert np.array_equal(decode_uri(data_uri(grey)), grey)
        jpeg = data_uri(np.full((8, 8, 3), 128, np.uint8), "jpeg")
        assert jpeg.startswith("data:image/jpeg;base64,")
        assert np.abs(decode_uri(jpeg).astype(int) - 128).max() <= 2

    def test_errors(self):
        with pytest.raises(ValueError, match="expected uint8"):
            data_uri(np.zeros((4, 4, 3), np.float32))
        with pytest.raises(ValueError, match="expected one of png, jpeg"):
            data_uri(np.zeros((4, 4), np.uint8), "gif")


class TestResizeTo:
    def test_longest_side_and_never_enlarges(self):
        img = np.zeros((100, 40, 3), np.float32)
        assert resize_to(img, 50).shape == (50, 20, 3)
        assert resize_to(img, 500) is img

    def test_area_mean_kept(self):
        img = np.random.default_rng(2).uniform(0, 1, (64, 64)).astype(np.float32)
        assert resize_to(img, 16).mean() == pytest.approx(img.mean(), abs=1e-5)


class TestHtmlTable:
    def test_escapes_and_exact_values(self):
        page = html_table(
            ["a<b", "x"], [["<script>", 0.123456789], ["n", 3]], table_id="t", total=["all", None]
        )
        parser = parse(page)
        assert not parser.errors and not parser.stack
        rows = parser.tables["t"]
        assert rows[0] == [("a<b", None), ("x", None)]
        assert rows[1] == [("<script>", None), ("0.1235", "0.123456789")]
        assert rows[2] == [("n", None), ("3", "3")]
        assert rows[3] == [("all", None), ("–", None)]
        assert "<script>" not in page

    def test_nan_and_inf(self):
        rows = parse(html_table(["v"], [[math.nan], [math.inf]])).tables["table0"]
        assert [r[0][0] for r in rows[1:]] == ["–", "∞"]


class TestRmseRows:
    def test_values_by_hand(self):
        metrics = {
            "photos": {
                "a.png": {"rmse": [0.1, 0.2, 0.3], "rmse_mean": 0.2},
                "b.png": {"rmse": [0.4, 0.5, 0.6]},
            }
        }
        rerender = {"photos": {"a.png": {"rmse_linear": 0.05, "rmse_srgb": 0.07, "psnr_h": 30.0}}}
        rows = rmse_rows(metrics, rerender)
        assert rows[0] == ["a.png", 0.1, 0.2, 0.3, 0.2, 0.05, 0.07, 30.0]
        assert rows[1][:4] == ["b.png", 0.4, 0.5, 0.6]
        assert rows[1][4] == pytest.approx(0.5)
        assert rows[1][5:] == [None, None, None]

    def test_errors(self):
        with pytest.raises(ValueError, match="no 'photos' table"):
            rmse_rows({}, None)
        with pytest.raises(ValueError, match=r"photos\['a'\].rmse=\[1\] but expected 3 values"):
            rmse_rows({"photos": {"a": {"rmse": [1]}}}, None)


class TestBenchmarkRows:
    HEADER = "s\th:m:s\tmax_rss\tmax_vms\tmax_uss\tmax_pss\tio_in\tio_out\tmean_load\tcpu_time\n"

    def write(self, path: Path, seconds: float, rss: str) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(self.HEADER + f"{seconds}\t0:00:01\t{rss}\t1\t1\t1\t0\t0\t50\t1\n")

    def test_groups_per_photo_rules(self, tmp_path):
        self.write(tmp_path / "relight.tsv", 12.5, "300.5")
        self.write(tmp_path / "linearise" / "a.tsv", 1.25, "100")
        self.write(tmp_path / "linearise" / "b.tsv", 2.5, "120.25")
        self.write(tmp_path / "report.tsv", 9.0, "50")
        (tmp_path / "broken.tsv").write_text("nonsense\n1\n")
        rows = {r[0]: r for r in benchmark_rows(tmp_path, exclude=("report",))}
        assert set(rows) == {"relight", "linearise (per photo)"}
        assert rows["relight"] == ["relight", 1, 12.5, 12.5, 300.5]
        assert rows["linearise (per photo)"] == ["linearise (per photo)", 2, 3.75, 2.5, 120.2]

    def test_missing_memory(self, tmp_path):
        self.write(tmp_path / "x.tsv", 1.0, "NA")
        assert benchmark_rows(tmp_path) == [["x", 1, 1.0, 1.0, None]]


class TestViews:
    def test_scaled_view_projects_to_scaled_pixels(self):
        view = camera([3.0, 0.5, 1.0], size=(200, 100))
        small = scaled_view(view, 50)
        assert (small.width, small.height) == (50, 25)
        point = np.array([[0.1, -0.2, 0.05]])
        uv, _ = view.project(point)
        uv_small, _ = small.project(point)
        np.testing.assert_allclose(uv_small, uv / 4.0, atol=1e-9)
        assert scaled_view(view, 400) is view

    def test_pick_views_spread_over_azimuth(self):
        angles = np.radians([0, 10, 20, 90, 180, 185, 270])
        views = [camera([3 * np.cos(a), 3 * np.sin(a), 1.0]) for a in angles]
        picks = pick_views(views, 2)
        az = sorted(np.degrees(np.arctan2(v.centre[1], v.centre[0])) % 360 for v in picks)
        assert len(picks) == 2 and az[1] - az[0] >= 90
        assert len(pick_views(views, 10)) == len(views)
        with pytest.raises(ValueError, match="no camera"):
            pick_views([], 2)

    def test_point_light_above_and_as_far(self):
        view = camera([3.0, 1.0, 0.5])
        target = np.zeros(3)
        pos = point_light_position(view, target)
        assert np.linalg.norm(pos) == pytest.approx(np.linalg.norm(view.centre))
        up = -view.cam_from_world[1, :3]
        assert pos @ up > 0.5 and pos @ view.centre > 0  # above the camera, on its side


class TestSkyProbes:
    def test_sun_where_said(self):
        view = camera([3.0, 0.0, 0.5])
        probes = sky_probes(32, view, np.zeros(3), count=3)
        assert [p[1].shape for p in probes] == [(32, 64, 3)] * 3
        dirs = sphere.latlong_directions(32, 64)
        to_cam = view.centre / np.linalg.norm(view.centre)
        for (_, env), elevation in zip(probes[:2], (45.0, 12.0), strict=True):
            sun = dirs[np.unravel_index(np.argmax(env.sum(2)), env.shape[:2])]
            assert np.degrees(np.arcsin(sun[2])) == pytest.approx(elevation, abs=4.0)
        front = dirs[np.unravel_index(np.argmax(probes[0][1].sum(2)), (32, 64))]
        back = dirs[np.unravel_index(np.argmax(probes[1][1].sum(2)), (32, 64))]
        assert front @ to_cam > 0.3 and back @ to_cam < -0.3
        assert probes[2][1].max() < 5.0  # overcast: no sun
        assert sky_probes(32, view, np.zeros(3), count=0) == []


class TestRegistrationSummary:
    def test_reconstructed(self):
        sfm = {"registered": ["a.jpg", "b.jpg", "c.jpg"], "unregistered": ["d.jpg"],
               "n_photos": 4, "mean_reprojection_error": 0.8, "n_points": 1200}  # fmt: skip
        lead, facts, unregistered = registration_summary(
            "reconstruct", sfm, {"summary": {"dense_views": 3, "fused_points": 5000}}
        )
        facts = dict(facts)
        assert lead.startswith("Reconstructed geometry")
        assert facts["photos given"] == 4 and facts["photos registered"] == 3
        assert facts["mean reprojection error (px)"] == 0.8 and facts["dense views"] == 3
        assert unregistered == ["d.jpg"]

    def test_given_and_missing(self):
        for geometry in ("given", "synthetic"):
            lead, facts, unregistered = registration_summary(geometry)
            assert "no registration ran" in lead and facts == [] and unregistered == []
        lead, facts, _ = registration_summary("reconstruct", None)
        assert "sfm/report.json) is missing" in lead and facts == []
        with pytest.raises(ValueError, match="geometry='colmap' but expected one of"):
            registration_summary("colmap")


class TestMaterialsFact:
    def test_pure_specular_materials_named(self):
        basis = ["lambert", "phong_n50", "phong_n500"]
        metrics = {"n_materials": 5, "basis": basis, "vertex_specular": {"lobes": [1, 2]}}
        assert materials_fact(metrics) == "5 (2 of them pure specular: phong_n50, phong_n500)"
        assert materials_fact({"n_materials": 3, "vertex_specular": {"lobes": []}}) == 3
        assert materials_fact({"n_materials": 3}) == 3 and materials_fact({}) is None


class TestOptionsAndInputs:
    def test_options(self):
        assert ReportOptions(probes=[Path("a.hdr")]).probes == ["a.hdr"]
        with pytest.raises(ValueError, match=r"report size=8 but expected an integer >= 16"):
            ReportOptions(size=8)
        with pytest.raises(ValueError, match="0 to 3"):
            ReportOptions(sky_probes=4)

    def test_inputs(self, tmp_path):
        common = {k: tmp_path / k for k in ("inventory", "mesh", "cameras", "model", "visibility",
                                            "metrics", "rerender")}  # fmt: skip
        with pytest.raises(ValueError, match="geometry='sfm' but expected one of synthetic"):
            ReportInputs(scene="s", geometry="sfm", masks={}, envmaps={}, rerenders={}, **common)
        with pytest.raises(ValueError, match=r"photos \['a'\] have an environment map but no"):
            ReportInputs(
                scene="s", geometry="given", masks={}, envmaps={"a": "a.exr"}, rerenders={},
                **common,
            )  # fmt: skip
        with pytest.raises(ValueError, match=r"no relight/model\.npz"):
            inputs_from_results(tmp_path)


# --------------------------------------------------------------------------------------------
# the tiny run's report


@pytest.fixture(scope="module")
def tiny_report(tiny_run) -> tuple[Path, str, PageParser]:
    path = tiny_run / "results" / "tiny" / "report" / "report.html"
    assert path.is_file(), f"rule report wrote no {path}"
    page = path.read_text(encoding="utf-8")
    return path, page, parse(page)


@pytest.mark.slow
class TestBuildReport:
    def test_valid_html(self, tiny_report):
        _, page, parser = tiny_report
        assert parser.doctype, "no <!DOCTYPE html>"
        assert not parser.errors, parser.errors[:5]
        assert parser.stack == [], f"unclosed elements {parser.stack}"
        assert "<title>relight report: tiny</title>" in page

    def test_self_contained(self, tiny_report):
        _, page, parser = tiny_report
        assert parser.images
        assert all(img["src"].startswith("data:image/") for img in parser.images)
        assert "http://" not in page and "https://" not in page and "file://" not in page

    def test_every_photo_and_its_envmap(self, tiny_report, tiny_run):
        _, page, parser = tiny_report
        scene = tiny_run / "results" / "tiny"
        stems = [e["stem"] for e in json.loads((scene / "inventory.json").read_text())["photos"]]
        assert len(stems) == 12
        envmaps = {img["alt"]: img["src"] for img in parser.images}
        for stem in stems:
            assert stem in page
            uri = envmaps[f"environment map {stem}"]
            img = decode_uri(uri)
            assert img.shape[1] == 2 * img.shape[0] >= 64  # a lat-long map
            assert img.std() > 1.0  # not a blank picture
            assert f"re-render {stem}" in envmaps and f"photo {stem}" in envmaps

    def test_rmse_table_equals_metrics(self, tiny_report, tiny_run):
        _, _, parser = tiny_report
        metrics = json.loads((tiny_run / "results/tiny/relight/metrics.json").read_text())
        rows = parser.tables["rmse"]
        body = {r[0][0]: r for r in rows[1:] if r[0][0] != "mean"}
        assert set(body) == set(metrics["photos"])
        for name, entry in metrics["photos"].items():
            cells = body[name]
            shown = [float(v) for _, v in cells[1:5]]
            assert shown == [*entry["rmse"], entry["rmse_mean"]]  # exact, from data-value
            for text, value in cells[1:5]:
                assert float(text) == pytest.approx(float(value), rel=1e-3)  # shown, 4 digits
        mean = next(r for r in rows if r[0][0] == "mean")
        assert float(mean[4][1]) == metrics["rmse_mean"]

    def test_sections_and_timings(self, tiny_report):
        _, page, parser = tiny_report
        for sid in ("photos", "geometry", "lighting", "relit", "errors", "evaluation", "timings"):
            assert f'<section id="{sid}">' in page and f'href="#{sid}"' in page
        assert "no registration ran" in page  # synthetic: given geometry
        stages = {r[0][0] for r in parser.tables["timings"][1:]}
        assert {"relight", "transport", "rerender (per photo)", "total"} <= stages
        relit = [img for img in parser.images if img["alt"].startswith("relit")]
        assert len(relit) == 3  # two skies and a point light
        for img in relit:
            assert decode_uri(img["src"]).std() > 5.0

    def test_albedo_facts_from_evaluation(self, tiny_report, tiny_run, tmp_path):
        from relight.report import _evaluation_section

        _, page, _ = tiny_report
        report = json.loads((tiny_run / "results/tiny/evaluation/evaluation.json").read_text())
        # the tiny scene has no held-out photos: the albedo per vertex only
        assert "images" not in report["albedo"]
        assert "albedo PSNR, observed vertices (dB)" in page
        assert "held-out images" not in page
        both = _evaluation_section(
            {"albedo": {"psnr": 27.53, "images": {"psnr": 33.53}}}, tmp_path, 64
        )
        assert "albedo PSNR, observed vertices (dB)</dt><dd>27.53" in both
        assert "albedo PSNR, held-out images (dB)</dt><dd>33.53" in both

    def test_user_probe_and_bad_probe(self, tiny_run, tmp_path):
        inputs = inputs_from_results(tiny_run / "results" / "tiny")
        assert inputs.geometry == "synthetic" and len(inputs.envmaps) == 12
        probe = np.zeros((16, 32, 3), np.float32)
        probe[:8] = [0.2, 0.6, 0.2]  # green sky, dark ground: the object lit green from above
        write_exr(tmp_path / "green.exr", probe)
        page = build_report(
            inputs,
            ReportOptions(size=64, probes=[str(tmp_path / "green.exr")], sky_probes=0, n_views=1),
        )
        imgs = {img["alt"]: img["src"] for img in parse(page).images}
        relit = decode_uri(imgs["relit: green.exr"])[:64]  # BGR, above the probe strip
        lit = relit.reshape(-1, 3)[relit.reshape(-1, 3).max(1) > 30]
        assert len(lit) > 100 and np.median(lit[:, 1]) > 1.3 * np.median(lit[:, 2])
        write_png(tmp_path / "ldr.png", np.zeros((16, 32, 3), np.uint8))
        with pytest.raises(ValueError, match=r"ldr.png: a light probe .* must be linear HDR"):
            build_report(inputs, ReportOptions(size=64, probes=[str(tmp_path / "ldr.png")]))

    def test_headless_browser_screenshot(self, tiny_report, tmp_path):
        path, _, _ = tiny_report
        shot = screenshot(path, tmp_path / "report.png", width=1200, height=3000)
        img = cv2.imread(str(shot), cv2.IMREAD_COLOR)
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert img.shape == (3000, 1200, 3)
        assert img.std() > 20.0  # not blank: text, photos and renders
        rows = img.reshape(3000, -1).std(1)
        assert (rows > 10).mean() > 0.3  # content over much of the page, not just a header
