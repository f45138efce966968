"""Tests of relight.linearise: sRGB transfer functions, overexposure/invalid masks, linearise()."""

from __future__ import annotations

import dataclasses
import hashlib
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from relight.imageio import Photo, read_photo, write_exr
from relight.linearise import (
    Encoding,
    LinearImage,
    LineariseOptions,
    decoding_summary,
    invalid_mask,
    linear_to_srgb,
    linearise,
    overexposure_mask,
    srgb_to_linear,
)

from .fresh_python import stdout_words

with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message='"Matplotlib" related API features')
    import colour


def _decode_closed_form(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return np.where(v < 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def _encode_closed_form(lin: np.ndarray) -> np.ndarray:
    lin = np.asarray(lin, dtype=np.float64)
    return np.where(lin <= 0.0031308, lin * 12.92, 1.055 * lin ** (1 / 2.4) - 0.055)


def _hash(arr: np.ndarray) -> tuple[str, tuple[int, ...], str]:
    return hashlib.sha256(arr.tobytes()).hexdigest(), arr.shape, str(arr.dtype)


def _photo(pixels: np.ndarray, *, is_float: bool = False, name: str = "synthetic.png") -> Photo:
    bit_depth = 32 if is_float else 8
    return Photo(pixels=pixels, is_float=is_float, bit_depth=bit_depth, path=Path(name))


def _distance_to(mask: np.ndarray) -> np.ndarray:
    """Brute-force Euclidean distance from every pixel to the nearest True pixel of mask."""
    ys, xs = np.nonzero(mask)
    yy, xx = np.mgrid[0 : mask.shape[0], 0 : mask.shape[1]]
    d2 = (yy[..., None] - ys) ** 2 + (xx[..., None] - xs) ** 2
    return np.sqrt(d2.min(axis=2))


GRID = np.linspace(0.0, 1.0, 100_001)


class TestSrgbToLinear:
    def test_values_by_hand(self) -> None:
        v = np.array([0.0, 0.04045, 0.5, 1.0], np.float32)
        got = srgb_to_linear(v)
        # 0.04045 is on the power segment; the two segments meet there to 3e-9 (the sRGB
        # constants are rounded), so 0.04045 / 12.92 = 0.0031308049 would do as well.
        want = [0.0, ((0.04045 + 0.055) / 1.055) ** 2.4, ((0.5 + 0.055) / 1.055) ** 2.4, 1.0]
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(got[1], 0.04045 / 12.92, atol=1e-8)
        np.testing.assert_allclose(got[2], 0.21404114, rtol=1e-7)

    def test_matches_closed_form(self) -> None:
        v = GRID.astype(np.float32)
        dev = np.abs(srgb_to_linear(v) - _decode_closed_form(v))
        assert dev.max() < 1e-7  # float32 rounding of values <= 1

    def test_matches_colour(self) -> None:
        v = GRID.astype(np.float32)
        want = colour.cctf_decoding(v.astype(np.float64), function="sRGB")
        np.testing.assert_allclose(srgb_to_linear(v), want, rtol=1e-7, atol=1e-9)

    def test_round_trip(self) -> None:
        v = GRID.astype(np.float32)
        assert np.abs(linear_to_srgb(srgb_to_linear(v)) - v).max() < 1e-6
        lin = (GRID**2).astype(np.float32)
        back = srgb_to_linear(linear_to_srgb(lin))
        assert np.abs(back - lin).max() < 1e-6

    @pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
    @pytest.mark.parametrize("shape", [(), (7,), (2, 3, 4), (5, 6, 3)])
    def test_shapes_and_dtype(self, dtype: type, shape: tuple[int, ...]) -> None:
        x: np.ndarray = np.random.default_rng(0).random(shape).astype(dtype)
        out = srgb_to_linear(x)
        assert out.shape == shape and out.dtype == np.float32
        assert linear_to_srgb(x).shape == shape

    def test_large_input_chunked(self) -> None:
        x = np.random.default_rng(1).random((1100, 1000, 3)).astype(np.float32)
        np.testing.assert_allclose(srgb_to_linear(x)[-1, -1], _decode_closed_form(x[-1, -1]))

    def test_monotonic(self) -> None:
        assert np.all(np.diff(srgb_to_linear(GRID.astype(np.float32))) >= 0)

    def test_input_not_modified(self) -> None:
        x = np.random.default_rng(2).random((4, 5, 3)).astype(np.float32)
        before = _hash(x)
        srgb_to_linear(x)
        linear_to_srgb(x)
        assert _hash(x) == before

    def test_exceptions(self) -> None:
        with pytest.raises(TypeError, match="dtype=uint8; divide integer code values by 255"):
            srgb_to_linear(np.zeros(3, np.uint8))
        with pytest.raises(TypeError, match="linear_to_srgb expects floating-point"):
            linear_to_srgb([0, 1])


class TestLinearToSrgb:
    def test_values_by_hand(self) -> None:
        lin = np.array([0.0, 0.003, 0.18, 1.0], np.float32)
        want = [0.0, 0.003 * 12.92, 1.055 * 0.18 ** (1 / 2.4) - 0.055, 1.0]
        np.testing.assert_allclose(linear_to_srgb(lin), want, rtol=1e-7, atol=1e-9)
        # at the knee the segments differ by 2.6e-8 (float32(0.0031308) lies just above it)
        knee = linear_to_srgb(np.array([0.0031308], np.float32))
        np.testing.assert_allclose(knee, 0.04045, atol=1e-7)

    def test_matches_closed_form_and_colour(self) -> None:
        lin = GRID.astype(np.float32)
        got = linear_to_srgb(lin)
        assert np.abs(got - _encode_closed_form(lin)).max() < 1e-7
        want = colour.cctf_encoding(lin.astype(np.float64), function="sRGB")
        np.testing.assert_allclose(got, want, rtol=1e-7, atol=1e-9)


class TestEncoding:
    def test_values(self) -> None:
        assert [e.value for e in Encoding] == ["srgb", "linear"]
        assert Encoding("linear") is Encoding.LINEAR
        assert Encoding.SRGB == "srgb"


class TestLineariseOptions:
    def test_defaults(self) -> None:
        opts = LineariseOptions()
        assert opts.encoding is Encoding.SRGB
        assert (opts.overexposure_level, opts.float_saturation, opts.dilate_px) == (0.98, None, 2)

    def test_string_encoding_coerced(self) -> None:
        assert LineariseOptions(encoding="linear").encoding is Encoding.LINEAR  # type: ignore[arg-type]

    def test_keyword_only(self) -> None:
        with pytest.raises(TypeError):
            LineariseOptions(Encoding.SRGB)  # type: ignore[call-arg]

    @pytest.mark.parametrize(
        ("kwargs", "error", "match"),
        [
            ({"encoding": "gamma"}, ValueError, "encoding='gamma' but expected one of 'srgb', "),
            ({"overexposure_level": 0.0}, ValueError, r"overexposure_level=0.0 .* \(0, 1\]"),
            ({"overexposure_level": 1.5}, ValueError, r"overexposure_level=1.5 .* \(0, 1\]"),
            ({"overexposure_level": float("nan")}, ValueError, "overexposure_level=nan"),
            ({"overexposure_level": "0.9"}, TypeError, "overexposure_level='0.9'"),
            ({"float_saturation": 0.0}, ValueError, "float_saturation=0.0 but expected a pos"),
            ({"float_saturation": float("inf")}, ValueError, "float_saturation=inf"),
            ({"dilate_px": -1}, ValueError, "dilate_px=-1 but expected an int >= 0"),
            ({"dilate_px": 1.5}, TypeError, "dilate_px=1.5 but expected an int >= 0"),
            ({"dilate_px": True}, TypeError, "dilate_px=True"),
        ],
    )
    def test_exceptions(self, kwargs: dict[str, object], error: type, match: str) -> None:
        with pytest.raises(error, match=match):
            LineariseOptions(**kwargs)  # type: ignore[arg-type]


class TestOverexposureMask:
    @staticmethod
    def _blob_image() -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng(3)
        img = (rng.random((48, 64, 3)) * 0.9).astype(np.float32)
        yy, xx = np.mgrid[0:48, 0:64]
        blob = (yy - 20) ** 2 + (xx - 30) ** 2 <= 25
        blob[40, 2] = True  # a lone clipped pixel, next to the border
        img[blob, 1] = 1.0  # one saturated channel is enough
        return img, blob

    @pytest.mark.parametrize("radius", [0, 1, 2, 3, 5])
    def test_blob_and_ring(self, radius: int) -> None:
        img, blob = self._blob_image()
        got = overexposure_mask(img, 0.98, radius)
        assert got.dtype == np.bool_ and got.shape == (48, 64)
        np.testing.assert_array_equal(got, _distance_to(blob) <= radius)

    def test_threshold_inclusive(self) -> None:
        img = np.zeros((8, 8, 3), np.float32)
        img[1, 1, 0] = np.float32(0.98)
        img[5, 5, 2] = np.nextafter(np.float32(0.98), np.float32(0))
        got = overexposure_mask(img, float(np.float32(0.98)), 0)
        assert got[1, 1] and not got[5, 5] and got.sum() == 1

    def test_nan_is_not_overexposed_and_2d_input(self) -> None:
        img = np.zeros((8, 8), np.float32)
        img[2, 2] = np.nan
        img[6, 6] = 7.0
        got = overexposure_mask(img, 5.0, 0)
        assert got[6, 6] and got.sum() == 1

    def test_nan_in_one_channel_does_not_hide_another(self) -> None:
        img = np.zeros((8, 8, 3), np.float32)
        img[3, 3] = (np.nan, 1.0, 0.0)
        assert overexposure_mask(img, 0.98, 0)[3, 3]

    def test_no_overexposure(self) -> None:
        assert not overexposure_mask(np.zeros((9, 9, 3), np.float32), 0.98, 4).any()

    def test_input_not_modified(self) -> None:
        img, _ = self._blob_image()
        before = _hash(img)
        overexposure_mask(img, 0.98, 2)
        assert _hash(img) == before

    def test_exceptions(self) -> None:
        with pytest.raises(TypeError, match="floating dtype"):
            overexposure_mask(np.zeros((8, 8, 3), np.uint8), 0.98, 2)
        with pytest.raises(ValueError, match=r"encoded.shape=\(8,\) but expected \(H, W\)"):
            overexposure_mask(np.zeros(8, np.float32), 0.98, 2)
        with pytest.raises(ValueError, match="level=inf but expected a finite number"):
            overexposure_mask(np.zeros((8, 8), np.float32), float("inf"), 2)
        with pytest.raises(ValueError, match="dilate_px=-2"):
            overexposure_mask(np.zeros((8, 8), np.float32), 0.98, -2)


class TestInvalidMask:
    def test_values(self) -> None:
        img = np.ones((6, 7, 3), np.float32)
        bad = [(0, 0, np.nan), (1, 1, np.inf), (2, 2, -np.inf), (3, 3, -1e-6)]
        for y, x, v in bad:
            img[y, x, (y % 3)] = v
        img[4, 4] = (0.0, -0.0, 1e30)  # all fine
        got = invalid_mask(img)
        want = np.zeros((6, 7), bool)
        for y, x, _ in bad:
            want[y, x] = True
        np.testing.assert_array_equal(got, want)

    def test_integer_and_2d(self) -> None:
        assert not invalid_mask(np.full((8, 8), 255, np.uint8)).any()
        assert invalid_mask(np.array([[-1, 0]], np.int16)).tolist() == [[True, False]]

    def test_from_exr_file(self, tmp_path: Path) -> None:
        rgb = np.full((10, 12, 3), 0.5, np.float32)
        rgb[1, 2, 0] = np.nan
        rgb[3, 4, 1] = np.inf
        rgb[5, 6, 2] = -np.inf
        rgb[7, 8, 0] = -0.25
        path = tmp_path / "bad.exr"
        write_exr(path, rgb)
        photo = read_photo(path)
        want = np.zeros((10, 12), bool)
        want[1, 2] = want[3, 4] = want[5, 6] = want[7, 8] = True
        np.testing.assert_array_equal(invalid_mask(photo.pixels), want)
        result = linearise(photo, None, LineariseOptions(encoding=Encoding.LINEAR))
        np.testing.assert_array_equal(result.valid, ~want)
        assert np.all(result.rgb[want] == 0) and np.all(result.rgb[~want] == 0.5)
        assert result.stats["invalid"] == 4

    def test_exceptions(self) -> None:
        with pytest.raises(TypeError, match="real numeric dtype"):
            invalid_mask(np.zeros((8, 8), bool))
        with pytest.raises(TypeError, match="pixels is list"):
            invalid_mask([[1.0]])  # type: ignore[arg-type]


class TestLinearise:
    @staticmethod
    def _integer_photo() -> Photo:
        rng = np.random.default_rng(4)
        codes = rng.integers(0, 240, (30, 40, 3), dtype=np.uint8)
        codes[10:14, 20:24, 0] = 255  # a clipped highlight
        return _photo(codes.astype(np.float32) / np.float32(255))

    def test_srgb_integer_photo(self) -> None:
        photo = self._integer_photo()
        result = linearise(photo, None, LineariseOptions(dilate_px=1))
        assert isinstance(result, LinearImage)
        assert result.rgb.dtype == np.float32 and result.rgb.shape == (30, 40, 3)
        np.testing.assert_allclose(result.rgb, _decode_closed_form(photo.pixels), atol=1e-7)
        over = _distance_to(photo.pixels.max(axis=2) >= 0.98) <= 1
        np.testing.assert_array_equal(result.valid, ~over)
        assert result.stats == {
            "pixels": 1200,
            "object_pixels": 1200,
            "overexposed": int(over.sum()),
            "invalid": 0,
            "valid": 1200 - int(over.sum()),
        }

    @pytest.mark.parametrize("bits", [8, 16])
    def test_srgb_identical_to_kernel_for_every_code(self, bits: int) -> None:
        levels = (1 << bits) - 1
        codes = np.arange(levels + 1, dtype=np.float32).reshape(-1, 16)
        stacked = np.stack([codes, codes[::-1], np.roll(codes, 5)], axis=2)
        pixels = (stacked / np.float32(levels)).astype(np.float32)  # exactly code / levels
        photo = Photo(pixels=pixels, is_float=False, bit_depth=bits, path=Path("codes.png"))
        result = linearise(photo, None, LineariseOptions(overexposure_level=1.0, dilate_px=0))
        np.testing.assert_array_equal(result.rgb, srgb_to_linear(pixels))

    def test_srgb_values_between_codes(self) -> None:
        """A hand-made Photo whose values are not code / 255 is decoded all the same."""
        pixels = np.random.default_rng(8).random((10, 12, 3)).astype(np.float32) * 0.9
        result = linearise(_photo(pixels), None, LineariseOptions())
        np.testing.assert_array_equal(result.rgb, srgb_to_linear(pixels))

    def test_linear_integer_photo(self) -> None:
        photo = self._integer_photo()
        result = linearise(photo, None, LineariseOptions(encoding=Encoding.LINEAR))
        np.testing.assert_array_equal(result.rgb, photo.pixels)
        assert result.rgb is not photo.pixels

    def test_user_mask_and_stats_within_object(self) -> None:
        photo = self._integer_photo()
        user = np.zeros((30, 40), bool)
        user[:, :22] = True  # covers half the dilated highlight
        result = linearise(photo, user, LineariseOptions(dilate_px=0))
        over = photo.pixels.max(axis=2) >= 0.98
        np.testing.assert_array_equal(result.valid, user & ~over)
        assert result.stats["object_pixels"] == 30 * 22
        assert result.stats["overexposed"] == 8  # rows 10-13, columns 20-21
        assert result.stats["valid"] == 30 * 22 - 8

    def test_float_photo_passes_through(self) -> None:
        rng = np.random.default_rng(5)
        pixels = (rng.random((16, 16, 3)) * 20).astype(np.float32)
        photo = _photo(pixels, is_float=True, name="probe.exr")
        result = linearise(photo, None, LineariseOptions(encoding=Encoding.LINEAR))
        np.testing.assert_array_equal(result.rgb, pixels)
        assert result.valid.all() and result.stats["overexposed"] == 0
        # with a saturation level, the same dilated mask as for integer photos
        opts = LineariseOptions(encoding=Encoding.LINEAR, float_saturation=19.0, dilate_px=1)
        result = linearise(photo, None, opts)
        np.testing.assert_array_equal(result.valid, ~overexposure_mask(pixels, 19.0, 1))
        assert 0 < result.stats["overexposed"] < 256

    def test_float_photo_with_srgb_is_an_error(self) -> None:
        photo = _photo(np.ones((8, 8, 3), np.float32), is_float=True, name="probe.exr")
        with pytest.raises(ValueError, match=re.escape("probe.exr: a float image (32-bit")):
            linearise(photo, None, LineariseOptions())
        with pytest.raises(ValueError, match="use encoding='linear'"):
            linearise(photo)

    def test_user_mask_shape_mismatch(self) -> None:
        photo = self._integer_photo()
        msg = "synthetic.png: user_mask.shape=(40, 30) but the photo's shape is (30, 40)"
        with pytest.raises(ValueError, match=re.escape(msg)):
            linearise(photo, np.ones((40, 30), bool), LineariseOptions())

    def test_type_errors(self) -> None:
        photo = self._integer_photo()
        with pytest.raises(TypeError, match="user_mask is uint8 but expected a bool ndarray"):
            linearise(photo, np.ones((30, 40), np.uint8))
        with pytest.raises(TypeError, match="photo is ndarray but expected"):
            linearise(photo.pixels)  # type: ignore[arg-type]
        with pytest.raises(TypeError, match="options is dict but expected LineariseOptions"):
            linearise(photo, None, {"encoding": "srgb"})  # type: ignore[arg-type]

    def test_inputs_not_modified(self) -> None:
        pixels = np.random.default_rng(6).random((12, 12, 3)).astype(np.float32)
        pixels[0, 0, 0] = np.nan
        pixels[1, 1] = 1.0
        photo = _photo(pixels, is_float=True, name="a.exr")
        user = np.random.default_rng(7).random((12, 12)) > 0.2
        before = (_hash(photo.pixels), _hash(user))
        opts = LineariseOptions(encoding=Encoding.LINEAR, float_saturation=0.99)
        result = linearise(photo, user, opts)
        assert (_hash(photo.pixels), _hash(user)) == before
        assert result.rgb[0, 0, 0] == 0 and np.isnan(photo.pixels[0, 0, 0])
        integer = self._integer_photo()
        before_int = _hash(integer.pixels)
        linearise(integer, None, LineariseOptions())
        assert _hash(integer.pixels) == before_int

    def test_from_png_file(self, tmp_path: Path) -> None:
        codes = np.full((32, 32, 3), 128, np.uint8)
        codes[8:11, 8:11] = 255
        path = tmp_path / "photo.png"
        Image.fromarray(codes).save(path)
        result = linearise(read_photo(path), None, LineariseOptions(dilate_px=2))
        blob = np.zeros((32, 32), bool)
        blob[8:11, 8:11] = True
        np.testing.assert_array_equal(result.valid, _distance_to(blob) > 2)
        np.testing.assert_allclose(
            result.rgb[20, 20], _decode_closed_form(np.array(128 / 255)), atol=1e-7
        )

    def test_result_is_a_dataclass(self) -> None:
        result = linearise(self._integer_photo())
        assert {f.name for f in dataclasses.fields(result)} == {"rgb", "valid", "stats"}


class TestLinearInputSkipsDecoding:
    """A linear scene (EXR/HDR photos) is not sRGB-decoded: the stage only masks."""

    def test_exr_file_round_trip_is_exact_where_unsaturated(self, tmp_path: Path) -> None:
        from relight.imageio import read_exr

        rng = np.random.default_rng(11)
        pixels = (rng.random((24, 32, 3)) * 8).astype(np.float32)
        pixels[3:5, 6:9] = 50.0  # a saturated highlight
        write_exr(tmp_path / "in.exr", pixels)
        photo = read_photo(tmp_path / "in.exr")
        opts = LineariseOptions(encoding=Encoding.LINEAR, float_saturation=40.0, dilate_px=1)
        result = linearise(photo, None, opts)
        write_exr(tmp_path / "out.exr", result.rgb)  # what the linearise rule writes
        out = read_exr(tmp_path / "out.exr")
        valid = result.valid
        assert 0 < (~valid).sum() < 40  # the highlight and its 1-px ring only
        np.testing.assert_array_equal(out[valid], pixels[valid])
        # an sRGB decoding would have changed every value (none is 0 or 1 here)
        assert not np.any(srgb_to_linear(pixels[valid] / 8) * 8 == pixels[valid])

    def test_summary_says_decoding_is_skipped(self) -> None:
        photo = _photo(np.ones((4, 4, 3), np.float32), is_float=True, name="a.exr")
        text = decoding_summary(photo, LineariseOptions(encoding=Encoding.LINEAR))
        assert text.startswith("32-bit float") and "sRGB decoding skipped" in text
        assert "saturation mask only (none" in text
        opts = LineariseOptions(encoding=Encoding.LINEAR, float_saturation=20.0)
        assert "(>= 20)" in decoding_summary(photo, opts)

    def test_summary_of_integer_photos(self) -> None:
        photo = _photo(np.zeros((4, 4, 3), np.float32))
        assert (
            decoding_summary(photo) == "8-bit sRGB: decoded to linear; overexposed at code >= 0.98"
        )
        linear = decoding_summary(photo, LineariseOptions(encoding=Encoding.LINEAR))
        assert "sRGB decoding skipped, code values taken as linear" in linear


class TestLazyColourImport:
    def test_linear_photos_never_import_colour_science(self):
        """colour-science (about 1.1 s to import) is loaded only to decode sRGB photos."""
        code = (
            "import sys, numpy as np\n"
            "from relight.imageio import Photo\n"
            "from relight.linearise import linearise, srgb_to_linear\n"
            "px = np.full((8, 8, 3), 0.5, np.float32)\n"
            "from relight.linearise import LineariseOptions\n"
            "opts = LineariseOptions(encoding='linear')\n"
            "linearise(Photo(pixels=px, is_float=True, bit_depth=32, path='x.exr'), options=opts)\n"
            "print('colour' in sys.modules)\n"
            "srgb_to_linear(np.array([0.5], np.float32))\n"
            "print('colour' in sys.modules)\n"
        )
        assert stdout_words(code) == ["False", "True"]

    def test_encoding_never_imports_colour_science(self):
        """Outputs for display (relight's PLY colours, re-render figures) need only encoding."""
        code = (
            "import sys, numpy as np\n"
            "from relight.linearise import linear_to_srgb\n"
            "linear_to_srgb(np.linspace(-0.1, 1.5, 11, dtype=np.float32))\n"
            "print('colour' in sys.modules)\n"
        )
        assert stdout_words(code) == ["False"]

    def test_encoding_outside_unit_range_matches_colour(self):
        """Negative and over-range values (NaN too) follow colour-science's sRGB encoding."""
        lin = np.array([-0.5, -1e-4, 0.0, 1.0, 1.7, 40.0, np.nan], np.float64)
        want = colour.cctf_encoding(lin, function="sRGB")
        np.testing.assert_allclose(linear_to_srgb(lin), want, rtol=1e-6, atol=1e-9)
