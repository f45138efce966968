"""Tests of relight.imageio: decoding photos and masks, EXR/PNG writers, atomic writes."""

from __future__ import annotations

import hashlib
import os
import re
import struct
from pathlib import Path

import cv2
import numpy as np
import OpenEXR
import pytest
from PIL import Image, ImageOps

from relight.imageio import (
    DEFAULT_MAX_PIXELS,
    ImageError,
    Photo,
    atomic_path,
    atomic_write_bytes,
    read_exr,
    read_mask,
    read_photo,
    write_exr,
    write_mask,
    write_png,
)

EXIF_ORIENTATION = 0x0112


# --------------------------------------------------------------------------------------------
# helpers


def _rgb8(h: int = 24, w: int = 40, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _asymmetric8(h: int = 24, w: int = 40) -> np.ndarray:
    """Flat blocks (JPEG-friendly) in a layout that every flip and transpose changes."""
    img = np.full((h, w, 3), 40, dtype=np.uint8)
    img[: h // 3, : w // 4] = (250, 30, 30)
    img[:, 3 * w // 4 :] = (30, 220, 60)
    img[2 * h // 3 :, : w // 2] = (40, 60, 230)
    return img


def _smooth8(h: int = 48, w: int = 64) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x / (w - 1), y / (h - 1), 0.5 + 0.4 * np.sin(x / 7.0 + y / 11.0)], axis=2)
    return np.round(img * 255).astype(np.uint8)


def _write_cv(path: Path, rgb: np.ndarray, params: list[int] | None = None) -> None:
    """Write with OpenCV, independently of the module under test (RGB in, BGR on disk)."""
    arr = rgb[..., ::-1] if rgb.ndim == 3 else rgb
    ok, buf = cv2.imencode(path.suffix, np.ascontiguousarray(arr), params or [])
    assert ok
    path.write_bytes(buf.tobytes())


def _write_exr_raw(path: Path, channels: dict[str, np.ndarray]) -> None:
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    # OpenEXR.File(header, channels) replaces the dict's arrays by Channel objects: pass a copy.
    OpenEXR.File(header, dict(channels)).write(str(path))


def _save_with_orientation(path: Path, rgb: np.ndarray, orientation: int) -> None:
    exif = Image.Exif()
    exif[EXIF_ORIENTATION] = orientation
    if path.suffix == ".jpg":
        Image.fromarray(rgb).save(path, exif=exif, quality=95)
    else:
        Image.fromarray(rgb).save(path, exif=exif)


def _write_tiff16(path: Path, rgb: np.ndarray, orientation: int) -> None:
    """Minimal uncompressed little-endian 16-bit RGB TIFF with an orientation tag.

    (Pillow cannot write 16-bit RGB.)
    """
    h, w, _ = rgb.shape
    data = rgb.astype("<u2").tobytes()
    bps_offset, data_offset = 8, 14
    ifd_offset = data_offset + len(data)
    short, long_ = 3, 4
    tags = [
        (256, long_, 1, w),
        (257, long_, 1, h),
        (258, short, 3, bps_offset),
        (259, short, 1, 1),
        (262, short, 1, 2),
        (273, long_, 1, data_offset),
        (274, short, 1, orientation),
        (277, short, 1, 3),
        (278, long_, 1, h),
        (279, long_, 1, len(data)),
        (284, short, 1, 1),
    ]
    out = bytearray(b"II*\x00" + struct.pack("<I", ifd_offset) + struct.pack("<3H", 16, 16, 16))
    out += data
    out += struct.pack("<H", len(tags))
    for tag, typ, count, value in tags:
        if typ == short and count == 1:
            out += struct.pack("<HHIHH", tag, typ, count, value, 0)
        else:
            out += struct.pack("<HHII", tag, typ, count, value)
    out += struct.pack("<I", 0)
    path.write_bytes(bytes(out))


def _pillow_rgb(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _array_hash(arr: np.ndarray) -> tuple[str, tuple[int, ...], str]:
    return hashlib.sha256(arr.tobytes()).hexdigest(), arr.shape, str(arr.dtype)


def _as8(photo: Photo) -> np.ndarray:
    return np.round(photo.pixels * 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------


class TestPhoto:
    def test_smoke(self) -> None:
        pixels = np.zeros((8, 9, 3), np.float32)
        photo = Photo(pixels=pixels, is_float=False, bit_depth=8, path="a")  # type: ignore[arg-type]
        assert photo.path == Path("a")
        assert photo.shape == (8, 9)

    def test_exceptions(self) -> None:
        ok = np.zeros((8, 8, 3), np.float32)
        with pytest.raises(TypeError, match="float32"):
            Photo(pixels=ok.astype(np.float64), is_float=True, bit_depth=32, path=Path("a"))
        with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
            Photo(pixels=ok[..., :2], is_float=True, bit_depth=32, path=Path("a"))
        with pytest.raises(ValueError, match="bit_depth=32 with is_float=False"):
            Photo(pixels=ok, is_float=False, bit_depth=32, path=Path("a"))


class TestReadPhoto:
    def test_png8_round_trip(self, tmp_path: Path) -> None:
        rgb = _rgb8()
        path = tmp_path / "a.png"
        Image.fromarray(rgb).save(path)
        photo = read_photo(path)
        assert photo.pixels.dtype == np.float32 and photo.pixels.shape == (24, 40, 3)
        assert (photo.is_float, photo.bit_depth, photo.path) == (False, 8, path)
        np.testing.assert_array_equal(photo.pixels, rgb.astype(np.float32) / np.float32(255))

    def test_png16_round_trip_exact(self, tmp_path: Path) -> None:
        rgb = np.random.default_rng(1).integers(0, 65536, (20, 30, 3), dtype=np.uint16)
        path = tmp_path / "a.png"
        _write_cv(path, rgb)
        photo = read_photo(path)
        assert (photo.is_float, photo.bit_depth) == (False, 16)
        np.testing.assert_array_equal(np.round(photo.pixels * 65535).astype(np.uint16), rgb)
        assert np.abs(photo.pixels - rgb / 65535.0).max() < 0.5 / 65535

    def test_tiff16_round_trip_exact(self, tmp_path: Path) -> None:
        rgb = np.random.default_rng(2).integers(0, 65536, (20, 30, 3), dtype=np.uint16)
        path = tmp_path / "a.tif"
        _write_cv(path, rgb)
        photo = read_photo(path)
        assert (photo.is_float, photo.bit_depth) == (False, 16)
        np.testing.assert_array_equal(np.round(photo.pixels * 65535).astype(np.uint16), rgb)

    def test_tiff8_round_trip(self, tmp_path: Path) -> None:
        rgb = _rgb8(seed=3)
        path = tmp_path / "a.tiff"
        Image.fromarray(rgb).save(path)
        photo = read_photo(path)
        assert photo.bit_depth == 8
        np.testing.assert_array_equal(_as8(photo), rgb)

    def test_jpeg_round_trip_within_jpeg_error(self, tmp_path: Path) -> None:
        rgb = _smooth8()
        path = tmp_path / "a.jpg"
        Image.fromarray(rgb).save(path, quality=95, subsampling=0)
        photo = read_photo(path)
        assert (photo.is_float, photo.bit_depth) == (False, 8)
        err = photo.pixels - rgb / 255.0
        assert np.abs(err).max() < 8 / 255
        assert np.abs(err).mean() < 1 / 255
        assert 10 * np.log10(1 / np.mean(err**2)) > 45  # PSNR in dB
        # The decoder itself adds nothing: OpenCV's result is Pillow's.
        pillow = _pillow_rgb(path)
        np.testing.assert_array_equal(_as8(photo), pillow)

    @pytest.mark.parametrize(("dtype", "bits"), [(np.float16, 16), (np.float32, 32)])
    def test_exr_round_trip(self, tmp_path: Path, dtype: type, bits: int) -> None:
        rng = np.random.default_rng(4)
        planes: dict[str, np.ndarray] = {
            c: (rng.random((16, 20)) * 100).astype(dtype) for c in "RGB"
        }
        planes["A"] = np.ones((16, 20), dtype)
        path = tmp_path / "a.exr"
        _write_exr_raw(path, planes)
        photo = read_photo(path)
        assert (photo.is_float, photo.bit_depth) == (True, bits)
        want = np.stack([planes[c] for c in "RGB"], axis=2).astype(np.float32)
        np.testing.assert_array_equal(photo.pixels, want)

    def test_exr_luminance_replicated(self, tmp_path: Path) -> None:
        y = np.random.default_rng(5).random((12, 10)).astype(np.float32)
        path = tmp_path / "y.exr"
        _write_exr_raw(path, {"Y": y})
        photo = read_photo(path)
        for c in range(3):
            np.testing.assert_array_equal(photo.pixels[..., c], y)

    def test_exr_missing_channel(self, tmp_path: Path) -> None:
        path = tmp_path / "z.exr"
        _write_exr_raw(path, {"R": np.zeros((8, 8), np.float32), "Z": np.zeros((8, 8), np.float32)})
        with pytest.raises(ImageError, match=re.escape(f"{path}: channel G missing (has: R, Z)")):
            read_photo(path)

    def test_hdr_round_trip_within_rgbe_precision(self, tmp_path: Path) -> None:
        rng = np.random.default_rng(6)
        rgb = (rng.random((20, 32, 3)) ** 3 * 50).astype(np.float32) + 1e-3
        path = tmp_path / "a.hdr"
        _write_cv(path, rgb)
        photo = read_photo(path)
        assert (photo.is_float, photo.bit_depth) == (True, 32)
        # RGBE: an 8-bit mantissa shared by the three channels, truncated by OpenCV's writer,
        # so the error is below 2 / 256 of the largest channel.
        err = np.abs(photo.pixels - rgb)
        assert np.all(err <= rgb.max(axis=2, keepdims=True) / 128)
        assert np.corrcoef(photo.pixels.ravel(), rgb.ravel())[0, 1] > 0.9999  # not BGR

    def test_grayscale_png_becomes_rgb(self, tmp_path: Path) -> None:
        gray = np.random.default_rng(7).integers(0, 256, (16, 12), dtype=np.uint8)
        path = tmp_path / "g.png"
        Image.fromarray(gray).save(path)
        photo = read_photo(path)
        assert photo.pixels.shape == (16, 12, 3)
        for c in range(3):
            np.testing.assert_array_equal(_as8(photo)[..., c], gray)

    def test_grayscale16_png_becomes_rgb(self, tmp_path: Path) -> None:
        gray = np.random.default_rng(8).integers(0, 65536, (16, 12), dtype=np.uint16)
        path = tmp_path / "g16.png"
        _write_cv(path, gray)
        photo = read_photo(path)
        assert photo.bit_depth == 16
        np.testing.assert_array_equal(np.round(photo.pixels[..., 1] * 65535), gray)

    def test_rgba_png_drops_alpha_keeps_rgb_order(self, tmp_path: Path) -> None:
        rgba = np.zeros((10, 10, 4), np.uint8)
        rgba[...] = (200, 100, 20, 7)
        path = tmp_path / "a.png"
        Image.fromarray(rgba, mode="RGBA").save(path)
        photo = read_photo(path)
        assert photo.pixels.shape == (10, 10, 3)
        np.testing.assert_array_equal(_as8(photo)[0, 0], (200, 100, 20))

    def test_cmyk_jpeg_comes_out_rgb(self, tmp_path: Path) -> None:
        path = tmp_path / "cmyk.jpg"
        Image.new("CMYK", (32, 24), (10, 200, 30, 40)).save(path, quality=95)
        photo = read_photo(path)
        assert photo.pixels.shape == (24, 32, 3)
        want = _pillow_rgb(path)
        np.testing.assert_allclose(_as8(photo).astype(int), want.astype(int), atol=3)

    @pytest.mark.parametrize("orientation", range(1, 9))
    @pytest.mark.parametrize("suffix", [".jpg", ".png", ".tif"])
    def test_exif_orientation_matches_pillow(
        self, tmp_path: Path, suffix: str, orientation: int
    ) -> None:
        path = tmp_path / f"o{orientation}{suffix}"
        _save_with_orientation(path, _asymmetric8(), orientation)
        with Image.open(path) as im:
            assert im.getexif()[EXIF_ORIENTATION] == orientation
            want = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
        got = _as8(read_photo(path))
        assert got.shape == want.shape
        # OpenCV and Pillow may differ by a code value on JPEG; exact otherwise.
        np.testing.assert_allclose(got.astype(int), want.astype(int), atol=2)

    @pytest.mark.parametrize("orientation", range(1, 9))
    def test_exif_orientation_tiff16(self, tmp_path: Path, orientation: int) -> None:
        rgb16 = _asymmetric8().astype(np.uint16) * np.uint16(257)
        path = tmp_path / f"o{orientation}.tif"
        _write_tiff16(path, rgb16, orientation)
        with Image.open(path) as im:  # Pillow reads 16-bit RGB as 8-bit RGB
            want = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
        photo = read_photo(path)
        assert photo.bit_depth == 16
        np.testing.assert_array_equal(_as8(photo), want)

    def test_orientations_differ(self, tmp_path: Path) -> None:
        """The orientation tests can fail: all 8 transforms of the test image differ."""
        seen = set()
        for orientation in range(1, 9):
            path = tmp_path / f"o{orientation}.png"
            _save_with_orientation(path, _asymmetric8(), orientation)
            seen.add(_array_hash(_as8(read_photo(path))))
        assert len(seen) == 8

    def test_input_file_not_modified(self, tmp_path: Path) -> None:
        path = tmp_path / "a.jpg"
        _save_with_orientation(path, _asymmetric8(), 6)
        before = _file_hash(path)
        read_photo(path)
        read_mask(path)
        assert _file_hash(path) == before

    @pytest.mark.parametrize("suffix", [".jpg", ".png", ".tif", ".exr", ".hdr"])
    def test_zero_bytes(self, tmp_path: Path, suffix: str) -> None:
        path = tmp_path / f"empty{suffix}"
        path.write_bytes(b"")
        with pytest.raises(ImageError, match=re.escape(f"{path}: empty file")):
            read_photo(path)

    @pytest.mark.parametrize("suffix", [".jpg", ".png", ".tif", ".exr", ".hdr"])
    def test_truncated(self, tmp_path: Path, suffix: str) -> None:
        full = tmp_path / f"full{suffix}"
        if suffix == ".exr":
            rng = np.random.default_rng(9)
            _write_exr_raw(full, {c: rng.random((64, 64)).astype(np.float32) for c in "RGB"})
        elif suffix == ".hdr":
            _write_cv(full, np.random.default_rng(9).random((64, 64, 3)).astype(np.float32))
        else:
            Image.fromarray(_rgb8(64, 64, seed=9)).save(full)
        data = full.read_bytes()
        path = tmp_path / f"half{suffix}"
        path.write_bytes(data[: len(data) // 2])
        with pytest.raises(ImageError, match=re.escape(f"{path}: cannot decode")):
            read_photo(path)

    @pytest.mark.parametrize("suffix", [".jpg", ".jpeg", ".png", ".tif", ".exr", ".hdr", ".pic"])
    def test_garbage(self, tmp_path: Path, suffix: str) -> None:
        path = tmp_path / f"garbage{suffix}"
        path.write_bytes(np.random.default_rng(10).bytes(4096))
        with pytest.raises(ImageError, match=re.escape(f"{path}: cannot decode")):
            read_photo(path)

    @pytest.mark.parametrize("name", ["a.bmp", "a.gif", "a.webp", "noext"])
    def test_unknown_extension(self, tmp_path: Path, name: str) -> None:
        path = tmp_path / name
        path.write_bytes(b"whatever")
        with pytest.raises(ImageError, match=re.escape(f"{path}: unknown extension")):
            read_photo(path)

    def test_content_of_another_format(self, tmp_path: Path) -> None:
        path = tmp_path / "actually_gif.png"
        Image.fromarray(_rgb8()).save(path, format="GIF")
        with pytest.raises(ImageError, match=re.escape(f"{path}: content is GIF")):
            read_photo(path)

    def test_missing_file_and_directory(self, tmp_path: Path) -> None:
        with pytest.raises(ImageError, match=re.escape(f"{tmp_path / 'no.jpg'}: cannot read")):
            read_photo(tmp_path / "no.jpg")
        folder = tmp_path / "dir.png"
        folder.mkdir()
        with pytest.raises(ImageError, match=re.escape(f"{folder}: not a regular file")):
            read_photo(folder)

    def test_too_small(self, tmp_path: Path) -> None:
        path = tmp_path / "tiny.png"
        Image.fromarray(_rgb8(7, 20)).save(path)
        with pytest.raises(ImageError, match=re.escape(f"{path}: 20 x 7 pixels is smaller")):
            read_photo(path)
        exr = tmp_path / "tiny.exr"
        _write_exr_raw(exr, {c: np.zeros((8, 4), np.float32) for c in "RGB"})
        with pytest.raises(ImageError, match=re.escape(f"{exr}: 4 x 8 pixels is smaller")):
            read_photo(exr)

    @pytest.mark.parametrize("suffix", [".png", ".exr", ".hdr"])
    def test_too_large(self, tmp_path: Path, suffix: str) -> None:
        path = tmp_path / f"big{suffix}"
        rgb = np.ones((16, 20, 3), np.float32)
        if suffix == ".exr":
            _write_exr_raw(path, {c: rgb[..., 0] for c in "RGB"})
        else:
            _write_cv(path, rgb if suffix == ".hdr" else rgb.astype(np.uint8))
        msg = f"{path}: 20 x 16 = 320 pixels exceeds max_pixels=319"
        with pytest.raises(ImageError, match=re.escape(msg)):
            read_photo(path, max_pixels=319)
        assert read_photo(path, max_pixels=320).shape == (16, 20)
        assert DEFAULT_MAX_PIXELS == 100_000_000

    def test_max_pixels_argument(self, tmp_path: Path) -> None:
        with pytest.raises(ValueError, match="max_pixels=10 but expected at least 64"):
            read_photo(tmp_path / "a.png", max_pixels=10)


class TestReadMask:
    def test_binary_png(self, tmp_path: Path) -> None:
        mask = np.random.default_rng(11).random((20, 30)) > 0.5
        path = tmp_path / "m.png"
        Image.fromarray(mask.astype(np.uint8) * 255).save(path)
        got = read_mask(path, (20, 30))
        assert got.dtype == np.bool_ and got.shape == (20, 30)
        np.testing.assert_array_equal(got, mask)

    def test_any_channel_nonzero(self, tmp_path: Path) -> None:
        rgb = np.zeros((10, 10, 3), np.uint8)
        rgb[1, 2, 0] = 1
        rgb[3, 4, 2] = 1
        path = tmp_path / "m.png"
        Image.fromarray(rgb).save(path)
        want = np.zeros((10, 10), bool)
        want[1, 2] = want[3, 4] = True
        np.testing.assert_array_equal(read_mask(path), want)

    def test_alpha_of_a_cutout_is_the_mask(self, tmp_path: Path) -> None:
        rgba = np.full((10, 12, 4), 255, np.uint8)
        rgba[..., 3] = 0
        rgba[2:5, 3:9, 3] = 255
        path = tmp_path / "cutout.png"
        Image.fromarray(rgba, mode="RGBA").save(path)
        np.testing.assert_array_equal(read_mask(path), rgba[..., 3] > 0)

    def test_opaque_alpha_is_ignored(self, tmp_path: Path) -> None:
        rgba = np.zeros((10, 12, 4), np.uint8)
        rgba[..., 3] = 255
        rgba[2:5, 3:9, :3] = 255
        path = tmp_path / "m.png"
        Image.fromarray(rgba, mode="RGBA").save(path)
        np.testing.assert_array_equal(read_mask(path), rgba[..., 0] > 0)

    def test_jpeg_ringing_is_not_object(self, tmp_path: Path) -> None:
        mask = np.zeros((32, 32), bool)
        mask[8:20, 5:27] = True
        path = tmp_path / "m.jpg"
        Image.fromarray(mask.astype(np.uint8) * 255).save(path, quality=75)
        assert (_pillow_rgb(path) % 255 != 0).any()  # the JPEG does ring
        np.testing.assert_array_equal(read_mask(path), mask)

    def test_exif_orientation_applied(self, tmp_path: Path) -> None:
        mask = np.zeros((16, 24), np.uint8)
        mask[:4, :6] = 255
        path = tmp_path / "m.png"
        _save_with_orientation(path, np.repeat(mask[..., None], 3, axis=2), 6)
        got = read_mask(path, (24, 16))
        np.testing.assert_array_equal(got, np.rot90(mask, k=-1) > 0)

    def test_write_read_round_trip(self, tmp_path: Path) -> None:
        mask = np.random.default_rng(12).random((9, 13)) > 0.3
        path = tmp_path / "sub" / "m.png"
        write_mask(path, mask)
        np.testing.assert_array_equal(read_mask(path, (9, 13)), mask)

    def test_exr_mask(self, tmp_path: Path) -> None:
        values = np.zeros((8, 10, 3), np.float32)
        values[1, 1, 2] = 0.5
        values[2, 2, 0] = np.nan
        path = tmp_path / "m.exr"
        write_exr(path, values)
        want = np.zeros((8, 10), bool)
        want[1, 1] = True
        np.testing.assert_array_equal(read_mask(path), want)

    def test_shape_mismatch(self, tmp_path: Path) -> None:
        path = tmp_path / "m.png"
        write_mask(path, np.ones((10, 12), bool))
        msg = f"{path}: mask is 12 x 10 (W x H) but the photo is 14 x 10"
        with pytest.raises(ImageError, match=re.escape(msg)):
            read_mask(path, (10, 14))

    def test_bad_shape_argument(self, tmp_path: Path) -> None:
        with pytest.raises(ValueError, match=r"shape=\(10,\) but expected \(H, W\)"):
            read_mask(tmp_path / "m.png", (10,))  # type: ignore[arg-type]

    def test_errors_name_the_file(self, tmp_path: Path) -> None:
        path = tmp_path / "m.png"
        path.write_bytes(b"")
        with pytest.raises(ImageError, match=re.escape(str(path))):
            read_mask(path)


class TestExr:
    def test_round_trip_exact(self, tmp_path: Path) -> None:
        rgb = (np.random.default_rng(13).standard_normal((9, 11, 3)) * 1e3).astype(np.float32)
        rgb[0, 0] = (np.inf, -np.inf, np.nan)
        before = _array_hash(rgb)
        path = tmp_path / "deep" / "er" / "a.exr"
        write_exr(path, rgb)
        assert _array_hash(rgb) == before
        back = read_exr(path)
        assert back.dtype == np.float32
        np.testing.assert_array_equal(back, rgb)

    def test_header_zip_float(self, tmp_path: Path) -> None:
        path = tmp_path / "a.exr"
        write_exr(path, np.zeros((8, 8, 3), np.float16))
        exr = OpenEXR.File(str(path), separate_channels=True)
        assert exr.header()["compression"] == OpenEXR.ZIP_COMPRESSION
        assert {n: c.pixels.dtype for n, c in exr.channels().items()} == dict.fromkeys(
            "RGB", np.dtype(np.float32)
        )

    def test_channel_names_and_order(self, tmp_path: Path) -> None:
        values = np.random.default_rng(14).random((8, 9, 2)).astype(np.float32)
        path = tmp_path / "a.exr"
        write_exr(path, values, channels=("Z", "A"))
        np.testing.assert_array_equal(read_exr(path, channels=("A", "Z")), values[..., ::-1])
        with pytest.raises(ImageError, match=re.escape(f"{path}: channel R missing (has: A, Z)")):
            read_exr(path)

    def test_single_channel_2d(self, tmp_path: Path) -> None:
        depth = np.random.default_rng(15).random((8, 9)).astype(np.float32)
        before = _array_hash(depth)
        path = tmp_path / "d.exr"
        write_exr(path, depth, channels=("Z",))
        assert _array_hash(depth) == before
        np.testing.assert_array_equal(read_exr(path, ("Z",))[..., 0], depth)

    def test_exceptions(self, tmp_path: Path) -> None:
        path = tmp_path / "a.exr"
        with pytest.raises(TypeError, match="floating"):
            write_exr(path, np.zeros((8, 8, 3), np.uint8))
        with pytest.raises(ValueError, match=r"expected \(H, W, 3\)"):
            write_exr(path, np.zeros((8, 8, 4), np.float32))
        with pytest.raises(ValueError, match=re.escape("suffix '.png' but expected '.exr'")):
            write_exr(tmp_path / "a.png", np.zeros((8, 8, 3), np.float32))
        with pytest.raises(ValueError, match="repeats a name"):
            write_exr(path, np.zeros((8, 8, 2), np.float32), channels=("R", "R"))
        assert list(tmp_path.iterdir()) == []


class TestWritePng:
    @pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
    @pytest.mark.parametrize("shape", [(10, 12), (10, 12, 3)])
    def test_round_trip(self, tmp_path: Path, dtype: type, shape: tuple[int, ...]) -> None:
        info = np.iinfo(dtype)
        img: np.ndarray = np.random.default_rng(16).integers(0, info.max + 1, shape, dtype=dtype)
        before = _array_hash(img)
        path = tmp_path / "a.png"
        write_png(path, img)
        assert _array_hash(img) == before
        back = np.asarray(cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_UNCHANGED))
        back = back[..., ::-1] if back.ndim == 3 else back
        np.testing.assert_array_equal(back, img)

    def test_rgb_order_on_disk(self, tmp_path: Path) -> None:
        img = np.zeros((8, 8, 3), np.uint8)
        img[...] = (255, 0, 0)
        path = tmp_path / "red.png"
        write_png(path, img)
        assert tuple(_pillow_rgb(path)[0, 0]) == (255, 0, 0)

    def test_exceptions(self, tmp_path: Path) -> None:
        with pytest.raises(TypeError, match="uint8 or uint16"):
            write_png(tmp_path / "a.png", np.zeros((8, 8), np.float32))  # type: ignore[arg-type]
        with pytest.raises(ValueError, match=r"expected \(H, W\) or \(H, W, 3\)"):
            write_png(tmp_path / "a.png", np.zeros((8, 8, 4), np.uint8))
        with pytest.raises(ValueError, match=re.escape("suffix '.jpg' but expected '.png'")):
            write_png(tmp_path / "a.jpg", np.zeros((8, 8), np.uint8))


class TestWriteMask:
    def test_values_0_255_8bit(self, tmp_path: Path) -> None:
        mask = np.eye(9, dtype=bool)
        path = tmp_path / "m.png"
        write_mask(path, mask)
        with Image.open(path) as im:
            assert im.mode == "L"
            values = np.asarray(im)
        assert set(np.unique(values)) == {0, 255}
        np.testing.assert_array_equal(values == 255, mask)

    def test_exceptions(self, tmp_path: Path) -> None:
        with pytest.raises(TypeError, match="bool ndarray"):
            write_mask(tmp_path / "m.png", np.eye(9, dtype=np.uint8))
        with pytest.raises(ValueError, match=r"expected \(H, W\)"):
            write_mask(tmp_path / "m.png", np.ones((9, 9, 1), bool))


class TestAtomicPath:
    def test_success(self, tmp_path: Path) -> None:
        target = tmp_path / "new" / "out.png"
        with atomic_path(target) as tmp:
            assert tmp.parent == target.parent
            assert tmp.suffix == ".png" and tmp != target
            assert tmp.exists() and not target.exists()
            tmp.write_bytes(b"abc")
        assert target.read_bytes() == b"abc"
        assert list(target.parent.iterdir()) == [target]

    def test_writer_raises_leaves_no_temp_and_keeps_old_file(self, tmp_path: Path) -> None:
        target = tmp_path / "out.exr"
        target.write_bytes(b"old")
        with pytest.raises(RuntimeError, match="writer failed"), atomic_path(target) as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("writer failed")
        assert target.read_bytes() == b"old"
        assert list(tmp_path.iterdir()) == [target]

    def test_writer_removes_temp_itself(self, tmp_path: Path) -> None:
        target = tmp_path / "out.bin"
        with pytest.raises(FileNotFoundError), atomic_path(target) as tmp:
            tmp.unlink()
        assert list(tmp_path.iterdir()) == []

    def test_opencv_writer_sees_the_suffix(self, tmp_path: Path) -> None:
        target = tmp_path / "out.png"
        with atomic_path(target) as tmp:
            assert cv2.imwrite(str(tmp), np.zeros((8, 8), np.uint8))
        with Image.open(target) as im:
            assert im.format == "PNG"

    def test_permissions_follow_umask(self, tmp_path: Path) -> None:
        umask = os.umask(0o022)
        os.umask(umask)
        target = tmp_path / "out.txt"
        atomic_write_bytes(target, b"x")
        assert target.stat().st_mode & 0o777 == 0o666 & ~umask


class TestAtomicWriteBytes:
    def test_replaces_existing(self, tmp_path: Path) -> None:
        target = tmp_path / "a" / "b.json"
        atomic_write_bytes(target, b"one")
        atomic_write_bytes(target, bytearray(b"two"))
        assert target.read_bytes() == b"two"
        assert list(target.parent.iterdir()) == [target]

    def test_type_error(self, tmp_path: Path) -> None:
        with pytest.raises(TypeError, match="data is str but expected bytes"):
            atomic_write_bytes(tmp_path / "a.txt", "text")  # type: ignore[arg-type]
