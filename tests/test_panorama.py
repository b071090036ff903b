import cv2
import numpy as np
import pytest
from ocnn_cli.models.images import (
    PanoramaError,
    check_equirectangular,
    load_panorama,
    read_image,
)

from ocnn_cli.panorama import nfov_views, roll_yaw


@pytest.fixture
def pano():
    rng = np.random.default_rng(0)
    return (rng.random((64, 128, 3)) * 255).astype(np.uint8)


def _write(path, image):
    assert cv2.imwrite(str(path), image[..., ::-1] if image.ndim == 3 else image)
    return path


def test_png_round_trip_is_rgb(tmp_path, pano):
    np.testing.assert_array_equal(read_image(_write(tmp_path / "a.png", pano)), pano)


def test_grayscale_becomes_three_channels(tmp_path, pano):
    image = read_image(_write(tmp_path / "g.png", pano[..., 0]))
    assert image.shape == (64, 128, 3)
    np.testing.assert_array_equal(image[..., 0], image[..., 2])


@pytest.mark.parametrize(
    "content, message",
    [
        (b"hello world", "not a JPEG or PNG"),
        (b"\x89PNG\r\n\x1a\n" + b"\x00" * 40, "corrupt PNG header"),
    ],
)
def test_non_images_are_refused(tmp_path, content, message):
    path = tmp_path / "bad.png"
    path.write_bytes(content)
    with pytest.raises(PanoramaError, match=message) as info:
        read_image(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_truncated_files_are_refused(tmp_path, pano, suffix):
    full = _write(tmp_path / f"full{suffix}", pano)
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    with pytest.raises(PanoramaError, match="truncated"):
        read_image(cut)


def test_16_bit_is_refused(tmp_path, pano):
    path = _write(tmp_path / "deep.png", pano[..., 0].astype(np.uint16) * 257)
    with pytest.raises(PanoramaError, match="not 8-bit"):
        read_image(path)


def test_tiny_and_huge_are_refused_by_header(tmp_path):
    with pytest.raises(PanoramaError, match="too small"):
        read_image(_write(tmp_path / "one.png", np.zeros((1, 1, 3), np.uint8)))
    big = _write(tmp_path / "big.png", np.zeros((200, 400, 3), np.uint8))
    with pytest.raises(PanoramaError, match="too large"):
        read_image(big, max_pixels=10_000)


def test_aspect_ratio_is_checked(tmp_path, pano):
    check_equirectangular(np.zeros((100, 201, 3), np.uint8), "ok.png")
    with pytest.raises(PanoramaError, match="not an equirectangular 2:1"):
        load_panorama(_write(tmp_path / "cam.png", np.zeros((768, 1280, 3), np.uint8)))
    assert load_panorama(tmp_path / "cam.png", force=True).shape == (768, 1280, 3)


def test_roll_yaw_whole_columns_is_exact(pano):
    np.testing.assert_array_equal(roll_yaw(pano, 90.0), np.roll(pano, -32, axis=1))
    np.testing.assert_array_equal(roll_yaw(pano, 360.0), pano)


def test_roll_yaw_half_column_interpolates(pano):
    half = roll_yaw(pano, 360.0 / 128 / 2).astype(float)
    expected = (pano.astype(float) + np.roll(pano, -1, axis=1)) / 2
    assert np.abs(half - expected).max() <= 1.0


def test_nfov_view_centre_looks_at_its_heading():
    pano = np.zeros((90, 180, 3), np.uint8)
    pano[40:50, 43:48] = 255  # heading 90 deg (column 45), horizon
    views = nfov_views(pano, size=64)
    assert views.shape == (4, 64, 64, 3)
    centre = views[:, 30:34, 30:34].reshape(4, -1).mean(axis=1)
    assert centre[1] > 200 and centre[0] < 10 and centre[2] < 10 and centre[3] < 10
