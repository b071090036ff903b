"""COLMAP's sparse models, text (`cameras.txt`, `images.txt`) and binary (`cameras.bin`,
`images.bin`), as COLMAP documents them ("Output Format").

`images.*` holds each registered image's ``QW QX QY QZ TX TY TZ`` (world to camera) and
camera id, `cameras.*` each camera's model. A 360 capture is registered either with COLMAP's
EQUIRECTANGULAR camera model (a spherical view, column 0 along -z) or as perspective views
cut from each panorama (cube faces, or `panorama_sfm.py`'s rig of virtual cameras named
``pano_camera<i>/<panorama name>``); `ocnn_cli.sfm.poses` says how a view becomes a pose.
A folder of numbered models (``sparse/0``, ``sparse/1``, ...) holds several reconstructions.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import BinaryIO

from ocnn_cli.sfm.geometry import (
    Model,
    ReconstructionError,
    View,
    finite_vector,
    rotation_from_quaternion,
)

# COLMAP's camera models: id -> (name, number of parameters), src/colmap/sensor/models.h.
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
    4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16), 12: ("SIMPLE_DIVISION", 4), 13: ("DIVISION", 5),
    14: ("SIMPLE_FISHEYE", 3), 15: ("FISHEYE", 4), 16: ("EUCM", 6), 17: ("EQUIRECTANGULAR", 2),
}
EQUIRECTANGULAR = "EQUIRECTANGULAR"
MODEL_NAMES = {name for name, _ in CAMERA_MODELS.values()}


def is_colmap(path: str | Path) -> bool:
    """Whether ``path`` is a COLMAP images file, a model folder or a folder of models."""
    path = Path(path)
    if path.name in ("images.txt", "images.bin"):
        return True
    return path.is_dir() and (_model_files(path) is not None or bool(_sub_models(path)))


def read_colmap(path: str | Path, index: int | None = None) -> Model:
    """The registered images of the model at ``path`` (an `images.txt`/`images.bin`, its
    folder, or a folder of numbered models: model ``index``, default the largest)."""
    path = Path(path)
    notes: list[str] = []
    if path.name in ("images.txt", "images.bin") and not path.is_file():
        raise ReconstructionError(f"{path}: cannot read (no such file)")
    if path.is_dir() and _model_files(path) is None:
        path, notes = _choose_model(path, index)
    elif index is not None:
        raise ReconstructionError(f"{path}: --reconstruction picks one of a folder's numbered "
                                  "models (sparse/0, sparse/1, ...); this is one model")
    files = _model_files(path.parent if path.is_file() else path, path if path.is_file() else None)
    if files is None:
        raise ReconstructionError(f"{path}: no COLMAP images.txt or images.bin")
    images, cameras = files
    camera_models = _read_cameras(cameras)
    views = []
    seen: set[str] = set()
    for where, name, q, t, camera_id in _read_images(images):
        if camera_id not in camera_models:
            raise ReconstructionError(f"{images}: {where}: camera {camera_id} is not in "
                                      f"{cameras.name}")
        if name in seen:
            raise ReconstructionError(f"{images}: {where}: image name {name!r} appears twice")
        seen.add(name)
        views.append(View(name=name, rotation=rotation_from_quaternion(images, where, q),
                          translation=t, spherical=camera_models[camera_id] == EQUIRECTANGULAR))
    return Model(path=images, views=views, metric=False, notes=notes)


def _model_files(folder: Path, images: Path | None = None) -> tuple[Path, Path] | None:
    """(images, cameras) of the model in ``folder``, text or binary, or None."""
    candidates = [images] if images is not None else [folder / "images.bin",
                                                      folder / "images.txt"]
    for file in candidates:
        if file.is_file():
            cameras = file.with_name("cameras" + file.suffix)
            if not cameras.is_file():
                raise ReconstructionError(f"{file}: no {cameras.name} beside it")
            return file, cameras
    return None


def _sub_models(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_dir() and p.name.isdigit()
                   and _model_files(p) is not None), key=lambda p: int(p.name))


def _choose_model(folder: Path, index: int | None) -> tuple[Path, list[str]]:
    models = _sub_models(folder)
    if not models:
        raise ReconstructionError(f"{folder}: no COLMAP model (images.txt or images.bin)")
    sizes = {int(p.name): sum(1 for _ in _read_images(_model_files(p)[0])) for p in models}
    if index is None:
        index = max(sizes, key=lambda i: (sizes[i], -i))
    elif index not in sizes:
        raise ReconstructionError(f"{folder}: --reconstruction {index}: no model {index} "
                                  f"(models: {', '.join(map(str, sizes))})")
    notes = []
    if len(models) > 1:
        others = sum(sizes.values()) - sizes[index]
        notes.append(f"{folder}: using model {index} ({sizes[index]} images) of {len(models)}; "
                     f"skipped {len(models) - 1} others ({others} images)")
    return folder / str(index), notes


def _read_cameras(path: Path) -> dict[int, str]:
    """Camera id -> model name."""
    if path.suffix == ".bin":
        with _open(path) as handle:
            out = {}
            for _ in range(_unpack(handle, path, "<Q")[0]):
                camera_id, model_id, _, _ = _unpack(handle, path, "<iiQQ")
                if model_id not in CAMERA_MODELS:
                    raise ReconstructionError(f"{path}: camera {camera_id}: unknown camera "
                                              f"model id {model_id}")
                name, n_params = CAMERA_MODELS[model_id]
                _unpack(handle, path, f"<{n_params}d")
                out[camera_id] = name
            return out
    out = {}
    for line_no, line in _text_lines(path):
        fields = line.split()
        if len(fields) < 4 or not fields[0].isdigit():
            raise ReconstructionError(f"{path}:{line_no}: expected CAMERA_ID MODEL WIDTH "
                                      "HEIGHT PARAMS[]")
        if fields[1] not in MODEL_NAMES:
            raise ReconstructionError(f"{path}:{line_no}: unknown camera model {fields[1]!r}")
        out[int(fields[0])] = fields[1]
    return out


def _read_images(path: Path):
    """(where, name, quaternion, translation, camera id) of each registered image."""
    if path.suffix == ".bin":
        yield from _read_images_bin(path)
        return
    lines = _text_lines(path, keep_blank=True)
    for line_no, line in lines:
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) < 10:
            raise ReconstructionError(
                f"{path}:{line_no}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, "
                f"got {len(fields)} fields")
        where = f"line {line_no} ({fields[9]!r})"
        values = finite_vector(path, where, "QW QX QY QZ TX TY TZ", fields[1:8], 7)
        if not fields[8].isdigit():
            raise ReconstructionError(f"{path}:{line_no}: CAMERA_ID {fields[8]!r} is not an id")
        next(lines, None)  # the image's POINTS2D line (may be empty)
        yield where, " ".join(fields[9:]), values[:4], values[4:], int(fields[8])


def _read_images_bin(path: Path):
    with _open(path) as handle:
        size = os.fstat(handle.fileno()).st_size
        for _ in range(_unpack(handle, path, "<Q")[0]):
            image_id, *values = _unpack(handle, path, "<I7d")
            camera_id = _unpack(handle, path, "<i")[0]
            name = bytearray()
            while (char := handle.read(1)) != b"\x00":
                if not char:
                    raise ReconstructionError(f"{path}: ends inside image {image_id}'s name")
                name += char
            try:
                text = name.decode("utf-8")
            except UnicodeDecodeError:
                raise ReconstructionError(f"{path}: image {image_id}: name is not UTF-8"
                                          ) from None
            where = f"image {image_id} ({text!r})"
            points_bytes = 24 * _unpack(handle, path, "<Q")[0]  # (x, y, point3D_id) each
            if points_bytes > size - handle.tell():
                raise ReconstructionError(f"{path}: ends inside {where}'s points")
            handle.seek(points_bytes, 1)
            values = finite_vector(path, where, "QW QX QY QZ TX TY TZ", values, 7)
            yield where, text, values[:4], values[4:], camera_id


def _open(path: Path) -> BinaryIO:
    try:
        return path.open("rb")
    except OSError as exc:
        raise ReconstructionError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _unpack(handle: BinaryIO, path: Path, fmt: str) -> tuple:
    size = struct.calcsize(fmt)
    data = handle.read(size)
    if len(data) != size:
        raise ReconstructionError(f"{path}: truncated (not a COLMAP binary model?)")
    return struct.unpack(fmt, data)


def _text_lines(path: Path, keep_blank: bool = False):
    """(line number, line) of a COLMAP text file, comments left out."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ReconstructionError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ReconstructionError(f"{path}: not a text file") from None
    return iter([(i, line) for i, line in enumerate(text.splitlines(), start=1)
                 if not line.startswith("#") and (keep_blank or line.strip())])

