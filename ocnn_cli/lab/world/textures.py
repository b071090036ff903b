"""Materials of the virtual world: procedural textures and framed wall pictures.

Every texture is generated with numpy the first time it is needed, from a seed derived from
its name, so the same name always gives the same pixels. Tiling textures repeat every
`size_m` metres on a face (physical scale); fitted ones (furniture fronts, pictures) stretch
over the whole face. `atlas()` packs all of them, with their mip levels, for the renderer.
"""

from __future__ import annotations

import functools
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

ASSETS = Path(__file__).parent / "assets"

Image = np.ndarray  # (h, w, 3) uint8 RGB
Maker = Callable[[np.random.Generator], np.ndarray]  # -> (h, w, 3) float RGB in 0..255


@dataclass(frozen=True)
class Material:
    """One texture of the library.

    kind: wall, floor, furniture, front (fitted furniture fronts), picture or special.
    size_m: (u, v) metres one repeat of a tiling texture covers; None = fitted to the face.
    """

    name: str
    kind: str
    size_m: tuple[float, float] | None
    make: Maker
    emissive: bool = False


# ---------------------------------------------------------------- noise and drawing helpers


def _noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float,
           stretch: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Tileable Gaussian-filtered noise, zero mean, unit std; sigma in pixels.

    stretch = (rows, cols) multiplies sigma per axis (wood grain is long along the plank).
    """
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(shape[0])[:, None] * sigma * stretch[0]
    fx = np.fft.fftfreq(shape[1])[None, :] * sigma * stretch[1]
    kernel = np.exp(-2.0 * np.pi**2 * (fy**2 + fx**2))
    out = np.fft.ifft2(np.fft.fft2(white) * kernel).real
    return (out - out.mean()) / (out.std() + 1e-9)


def _rgb(colour: tuple[int, int, int]) -> np.ndarray:
    return np.asarray(colour, dtype=np.float64)


def _shade(base: tuple[int, int, int], factor: np.ndarray) -> np.ndarray:
    """base colour times a (h, w) brightness field -> (h, w, 3)."""
    return factor[..., None] * _rgb(base)


def _jitter(rng: np.random.Generator, colour: np.ndarray, amount: float) -> np.ndarray:
    return colour * (1.0 + amount * rng.standard_normal()) * (1.0 + 0.3 * amount
                                                             * rng.standard_normal(3))


# ---------------------------------------------------------------- tiling makers


def _paint(base: tuple[int, int, int], size: int = 256) -> Maker:
    def make(rng):
        f = 1.0 + 0.015 * _noise(rng, (size, size), 10) + 0.02 * _noise(rng, (size, size), 1.0)
        return _shade(base, f)
    return make


def _stripes(colours: list[tuple[int, int, int]], widths: list[int], size: int = 256) -> Maker:
    """Vertical wallpaper stripes; widths in pixels must add up to a divisor of size."""
    def make(rng):
        period = sum(widths)
        band = np.concatenate([np.full(w, i) for i, w in enumerate(widths)])
        cols = np.asarray([_rgb(colours[i % len(colours)]) for i in band[np.arange(size) % period]])
        f = 1.0 + 0.04 * _noise(rng, (size, size), 1.0) + 0.03 * _noise(rng, (size, size), 10)
        return f[..., None] * cols[None, :, :]
    return make


def _damask(ground: tuple[int, int, int], ink: tuple[int, int, int], cells: int,
            size: int = 256) -> Maker:
    """A repeating ornamental motif (a lattice of rounded diamonds and dots)."""
    def make(rng):
        v, u = np.mgrid[0:size, 0:size] / size * cells
        a = np.cos(2 * np.pi * u) * np.cos(2 * np.pi * v)
        b = np.cos(4 * np.pi * (u + v)) * 0.35 + np.cos(4 * np.pi * (u - v)) * 0.35
        motif = np.clip((a + b - 0.55) * 6.0, 0.0, 1.0)
        g = 1.0 + 0.04 * _noise(rng, (size, size), 1.0)
        out = (1 - motif[..., None]) * _rgb(ground) + motif[..., None] * _rgb(ink)
        return out * g[..., None]
    return make


def _dots(ground: tuple[int, int, int], ink: tuple[int, int, int], cells: int,
          size: int = 256) -> Maker:
    def make(rng):
        v, u = np.mgrid[0:size, 0:size] / size * cells
        shift = (np.floor(v) % 2) * 0.5
        du, dv = (u + shift) % 1.0 - 0.5, v % 1.0 - 0.5
        dot = np.clip((0.22 - np.hypot(du, dv)) * 40.0, 0.0, 1.0)
        g = 1.0 + 0.04 * _noise(rng, (size, size), 1.0) + 0.03 * _noise(rng, (size, size), 12)
        out = (1 - dot[..., None]) * _rgb(ground) + dot[..., None] * _rgb(ink)
        return out * g[..., None]
    return make


def _planks(base: tuple[int, int, int], rows: int, per_row: int, vertical: bool = False,
            size: int = 256) -> Maker:
    """Wood planks along u (or v when vertical) with grain, joints and colour per plank."""
    def make(rng):
        h = size // rows
        grain = _noise(rng, (size, size), 2.0, stretch=(1.0, 0.08))
        fine = _noise(rng, (size, size), 0.8)
        out = np.zeros((size, size, 3))
        col = np.arange(size)
        for r in range(rows):
            offset = rng.integers(0, size)
            plank_of = ((col + offset) * per_row // size) % per_row
            colours = np.asarray([_jitter(rng, _rgb(base), 0.12) for _ in range(per_row)])
            phases = rng.uniform(0, 2 * np.pi, per_row)
            rs = slice(r * h, (r + 1) * h)
            ring = 0.5 + 0.5 * np.sin(grain[rs] * 3.0 + phases[plank_of][None, :])
            f = 0.82 + 0.22 * ring + 0.04 * fine[rs]
            block = f[..., None] * colours[plank_of][None, :, :]
            joint = ((col + offset) * per_row % size) < per_row * 2
            block[:, joint] *= 0.45
            block[:2] *= 0.45
            out[rs] = block
        v, u = np.mgrid[0:size, 0:size]
        for _ in range(rows * per_row):  # knots: dark rings stretched along the grain
            ku, kv = rng.uniform(0, size), rng.uniform(0, size)
            du = (u - ku + size / 2) % size - size / 2
            dv = (v - kv + size / 2) % size - size / 2
            r = np.hypot(du / rng.uniform(5, 9), dv / rng.uniform(2, 3.5))
            out *= (1.0 - 0.5 * np.clip(1.3 - r, 0, 1) - 0.15 * np.clip(1.2 - abs(r - 1.6), 0,
                                                                          1))[..., None]
        return out.transpose(1, 0, 2) if vertical else out
    return make


def _tiles(colours: list[tuple[int, int, int]], n: int, grout: tuple[int, int, int],
           checker: bool = False, size: int = 256) -> Maker:
    def make(rng):
        v, u = np.mgrid[0:size, 0:size]
        iu, iv = u * n // size, v * n // size
        idx = (iu + iv) % 2 if checker else rng.integers(0, len(colours), (n, n))[iv, iu]
        base = np.asarray([_rgb(c) for c in colours])[idx]
        jit = 1.0 + 0.05 * rng.standard_normal((n, n))[iv, iu]
        f = jit + 0.05 * _noise(rng, (size, size), 1.0) + 0.04 * _noise(rng, (size, size), 8)
        out = base * f[..., None]
        edge = (u * n % size < 3 * n) | (v * n % size < 3 * n)
        out[edge] = _rgb(grout) * (1.0 + 0.08 * rng.standard_normal((int(edge.sum()), 1)))
        return out
    return make


def _brick(brick: tuple[int, int, int], mortar: tuple[int, int, int], size: int = 256) -> Maker:
    def make(rng):
        rows, per_row = 16, 4
        h, w = size // rows, size // per_row
        v, u = np.mgrid[0:size, 0:size]
        iv = v // h
        shifted = (u + (iv % 2) * (w // 2)) % size
        iu = shifted // w
        jit = 1.0 + 0.13 * rng.standard_normal((rows, per_row))[iv, iu]
        tone = rng.uniform(-1, 1, (rows, per_row, 3))[iv, iu] * 0.025
        f = jit + 0.07 * _noise(rng, (size, size), 1.0) + 0.05 * _noise(rng, (size, size), 6)
        out = _rgb(brick) * (f[..., None] + tone)
        gap = (v % h < 3) | (shifted % w < 3)
        out[gap] = _rgb(mortar) * (1.0 + 0.1 * _noise(rng, (size, size), 1.0)[gap][:, None])
        return out
    return make


def _concrete(base: tuple[int, int, int], formwork: bool = False, size: int = 256) -> Maker:
    """Cast concrete; with formwork, the panel seams and tie holes of fair-faced walls."""
    def make(rng):
        f = 1.0 + 0.06 * _noise(rng, (size, size), 2) + 0.035 * _noise(rng, (size, size), 25)
        pits = _noise(rng, (size, size), 0.7) > 2.3
        f[pits] *= 0.6
        if formwork:
            v, u = np.mgrid[0:size, 0:size]
            f[(u % (size // 2) < 2) | (v % (size // 2) < 2)] *= 0.82
            q = size // 4
            holes = np.hypot((u % (size // 2)) - q, (v % (size // 2)) - q) < 5
            f[holes] *= 0.45
        return _shade(base, f)
    return make


def _terrazzo(base: tuple[int, int, int], chips: list[tuple[int, int, int]],
              size: int = 256) -> Maker:
    """Cement with scattered stone chips, a common floor of offices and lobbies."""
    def make(rng):
        out = _shade(base, 1.0 + 0.04 * _noise(rng, (size, size), 6))
        for _ in range(700):
            cx, cy = rng.integers(0, size, 2)
            rx, ry = rng.uniform(1.5, 4.5, 2)
            colour = _rgb(chips[rng.integers(len(chips))]) * rng.uniform(0.85, 1.15)
            cv2.ellipse(out, (int(cx), int(cy)), (int(rx), int(ry)), float(rng.uniform(0, 180)),
                        0, 360, tuple(float(c) for c in colour), -1)
        return out
    return make


def _carpet(base: tuple[int, int, int], fleck: tuple[int, int, int], size: int = 256) -> Maker:
    def make(rng):
        f = 1.0 + 0.10 * _noise(rng, (size, size), 0.7) + 0.08 * _noise(rng, (size, size), 7)
        flecks = (_noise(rng, (size, size), 0.9) > 1.6)[..., None]
        return np.where(flecks, _rgb(fleck), _rgb(base)) * f[..., None]
    return make


def _carpet_tiles(base: tuple[int, int, int], fleck: tuple[int, int, int],
                  size: int = 256) -> Maker:
    """Office carpet tiles: quarter-turned tiles (so their shade alternates) and seams."""
    def make(rng):
        carpet = _carpet(base, fleck, size)(rng)
        v, u = np.mgrid[0:size, 0:size]
        n = 2
        shade = np.where((u * n // size + v * n // size) % 2 == 0, 1.06, 0.92)
        stripes = 1.0 + 0.05 * np.sin(2 * np.pi * np.where(shade > 1, u, v) / 6.0)
        seam = (u * n % size < 2 * n) | (v * n % size < 2 * n)
        return carpet * (shade * stripes * np.where(seam, 0.75, 1.0))[..., None]
    return make


def _fabric(base: tuple[int, int, int], size: int = 256) -> Maker:
    def make(rng):
        v, u = np.mgrid[0:size, 0:size]
        weave = 0.5 + 0.25 * (np.sin(2 * np.pi * u / 4) * np.sign(np.sin(2 * np.pi * v / 8)))
        f = 0.85 + 0.2 * weave + 0.06 * _noise(rng, (size, size), 1.0) \
            + 0.06 * _noise(rng, (size, size), 16)
        return _shade(base, f)
    return make


def _marble(base: tuple[int, int, int], vein: tuple[int, int, int], size: int = 256) -> Maker:
    """Veined stone: two families of turbulent veins over a faint cloudy ground."""
    def make(rng):
        v, u = np.mgrid[0:size, 0:size] / size
        veins = np.zeros((size, size))
        for k, (a, b) in enumerate(((2, 1), (1, -2))):
            turb = _noise(rng, (size, size), 14) + 0.4 * _noise(rng, (size, size), 4)
            line = np.abs(np.sin(np.pi * (a * u + b * v) + 0.7 * turb))
            veins = np.maximum(veins, np.exp(-(line / (0.06 + 0.04 * k)) ** 2) * (1 - 0.45 * k))
        cloud = 1.0 + 0.03 * _noise(rng, (size, size), 18)[..., None]
        w = veins[..., None]
        return ((1 - w) * _rgb(base) + w * _rgb(vein)) * cloud
    return make


def _brushed(base: tuple[int, int, int], size: int = 256) -> Maker:
    def make(rng):
        f = 1.0 + 0.08 * _noise(rng, (size, size), 1.0, stretch=(1.0, 20.0)) \
            + 0.04 * _noise(rng, (size, size), 20)
        return _shade(base, f)
    return make


# ---------------------------------------------------------------- fitted fronts

_BOOK_COLOURS = [(142, 38, 36), (30, 60, 110), (40, 100, 60), (200, 170, 70), (220, 220, 205),
                 (90, 40, 90), (30, 30, 30), (190, 90, 40), (80, 140, 170), (160, 150, 130)]


def _bookshelf(wood: tuple[int, int, int], shelves: int, w: int = 256, h: int = 512) -> Maker:
    def make(rng):
        out = np.zeros((h, w, 3)) + _rgb(wood) * 0.35  # the dark back
        board = max(4, h // 48)
        gap = h // shelves
        for s in range(shelves):
            top, bottom = s * gap + board, (s + 1) * gap
            x = 6
            while x < w - 6:
                bw = int(rng.integers(6, 16))
                bh = int((bottom - top) * rng.uniform(0.62, 0.95))
                if rng.random() < 0.08:  # a gap between books
                    x += bw
                    continue
                c = _jitter(rng, _rgb(_BOOK_COLOURS[rng.integers(len(_BOOK_COLOURS))]), 0.1)
                x1 = min(x + bw, w - 6)
                out[bottom - bh:bottom, x:x1] = c
                band = bottom - bh + int(bh * rng.uniform(0.1, 0.25))
                out[band:band + 2, x:x1] = np.minimum(c * 1.6 + 40, 255)
                out[bottom - bh:bottom, x1 - 1:x1] *= 0.5
                x = x1
        for s in range(shelves + 1):
            y = min(s * gap, h - board)
            out[y:y + board] = _rgb(wood)
        out[:, :6] = _rgb(wood)
        out[:, -6:] = _rgb(wood)
        f = 1.0 + 0.05 * _noise(rng, (h, w), 1.0)
        return out * f[..., None]
    return make


def _panel_front(wood: tuple[int, int, int], doors: int, rows: int, handle: tuple[int, int, int],
                 w: int = 256, h: int = 256) -> Maker:
    """Cabinet / drawer / wardrobe fronts: a grid of doors with bevels and handles."""
    def make(rng):
        out = np.zeros((h, w, 3))
        grain = _noise(rng, (h, w), 2.0, stretch=(0.1, 1.0))
        dw, dh = w // doors, h // rows
        for i in range(doors):
            for j in range(rows):
                x0, y0 = i * dw, j * dh
                c = _jitter(rng, _rgb(wood), 0.04)
                out[y0:y0 + dh, x0:x0 + dw] = c * 0.55
                out[y0 + 3:y0 + dh - 3, x0 + 3:x0 + dw - 3] = c * 1.08
                out[y0 + 12:y0 + dh - 12, x0 + 12:x0 + dw - 12] = c * 0.95
                hx = x0 + (dw - 20 if i % 2 == 0 else 14) if rows == 1 else x0 + dw // 2 - 16
                hy = y0 + dh // 2 - 16 if rows == 1 else y0 + dh // 2 - 3
                hw_, hh_ = (6, 32) if rows == 1 else (32, 6)
                out[hy:hy + hh_, hx:hx + hw_] = _rgb(handle)
        return out * (1.0 + 0.05 * grain)[..., None]
    return make


def _whiteboard(w: int = 256, h: int = 128) -> Maker:
    def make(rng):
        out = np.full((h, w, 3), 238.0)
        pens = [(30, 40, 160), (170, 30, 30), (30, 30, 30), (20, 120, 40)]
        for _ in range(14):
            start = rng.uniform([20, 15], [w - 20, h - 15])
            pts = np.cumsum(rng.normal(0, 9, (8, 2)), axis=0) + start
            pts = np.clip(pts, 8, [w - 8, h - 8]).astype(np.int32)
            cv2.polylines(out, [pts], False, pens[rng.integers(len(pens))], 2, cv2.LINE_AA)
        out[:5], out[-5:], out[:, :5], out[:, -5:] = 150, 150, 150, 150
        return out
    return make


def _pinboard(w: int = 256, h: int = 128) -> Maker:
    """Cork with pinned notes and photos: the clutter of an office wall."""
    def make(rng):
        f = 1.0 + 0.12 * _noise(rng, (h, w), 0.8) + 0.06 * _noise(rng, (h, w), 6)
        out = _shade((170, 125, 80), f)
        papers = [(245, 240, 200), (250, 250, 250), (255, 200, 210), (200, 230, 255),
                  (210, 245, 190)]
        for _ in range(int(rng.integers(7, 12))):
            pw, ph = int(rng.integers(18, 48)), int(rng.integers(16, 40))
            x0, y0 = int(rng.integers(6, w - pw - 6)), int(rng.integers(6, h - ph - 6))
            out[y0:y0 + ph, x0:x0 + pw] = papers[rng.integers(len(papers))]
            for line in range(y0 + 5, y0 + ph - 3, 5):  # lines of "text"
                end = x0 + 4 + int(rng.integers(pw // 3, pw - 6))
                out[line:line + 1, x0 + 4:end] = 70
            out[y0 + 1:y0 + 4, x0 + pw // 2 - 1:x0 + pw // 2 + 2] = (200, 30, 30)  # the pin
        out[:5], out[-5:], out[:, :5], out[:, -5:] = 110, 110, 110, 110
        return out
    return make


def _screen(w: int = 256, h: int = 128) -> Maker:
    def make(rng):
        v, u = np.mgrid[0:h, 0:w]
        out = np.zeros((h, w, 3)) + (22.0 + 15.0 * (u / w + 1 - v / h))[..., None]
        out[:6], out[-10:], out[:, :6], out[:, -6:] = 8, 8, 8, 8
        out[-7:-4, w // 2 - 4:w // 2 + 4] = (60, 160, 230)
        return out
    return make


# ---------------------------------------------------------------- pictures

@functools.cache
def _photo(name: str) -> np.ndarray:
    bgr = cv2.imread(str(ASSETS / f"{name}.jpg"), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(ASSETS / f"{name}.jpg")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float64)


def _recolour(img: np.ndarray, how: str) -> np.ndarray:
    if how == "grey":
        return np.repeat(img.mean(axis=2, keepdims=True), 3, axis=2)
    if how == "sepia":
        g = img.mean(axis=2, keepdims=True)
        return g * np.array([1.07, 0.9, 0.68])
    if how == "swap":
        return img[..., [2, 0, 1]]
    if how == "warm":
        return img * np.array([1.15, 1.0, 0.78])
    if how == "poster":
        return np.round(img / 64.0) * 64.0
    if how == "invert":
        return 255.0 - img
    return img


@dataclass(frozen=True)
class PictureSpec:
    """A framed wall picture: a photo, a crop (fractions x0, y0, x1, y1), a recolouring."""

    photo: str
    crop: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)
    colour: str = "none"
    frame: tuple[int, int, int] = (40, 28, 20)

    def image(self) -> np.ndarray:
        img = _photo(self.photo)
        h, w = img.shape[:2]
        x0, y0, x1, y1 = self.crop
        img = img[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w)]
        return _recolour(img, self.colour)


_DARK, _BLACK, _WHITE, _GOLD = (52, 34, 22), (18, 18, 18), (235, 232, 225), (170, 135, 60)
PICTURES: dict[str, PictureSpec] = {
    "astronaut": PictureSpec("astronaut", frame=_BLACK),
    "astronaut-face": PictureSpec("astronaut", (0.3, 0.0, 0.8, 0.5), frame=_GOLD),
    "astronaut-sepia": PictureSpec("astronaut", colour="sepia", frame=_DARK),
    "camera": PictureSpec("camera", frame=_WHITE),
    "camera-detail": PictureSpec("camera", (0.15, 0.05, 0.75, 0.65), "sepia", _DARK),
    "chelsea": PictureSpec("chelsea", frame=_DARK),
    "chelsea-grey": PictureSpec("chelsea", (0.15, 0.0, 0.85, 1.0), "grey", _BLACK),
    "chelsea-poster": PictureSpec("chelsea", colour="poster", frame=_WHITE),
    "coffee": PictureSpec("coffee", frame=_BLACK),
    "coffee-cup": PictureSpec("coffee", (0.2, 0.05, 0.75, 0.75), "swap", _WHITE),
    "hubble": PictureSpec("hubble_deep_field", frame=_BLACK),
    "hubble-crop": PictureSpec("hubble_deep_field", (0.5, 0.4, 1.0, 0.9), frame=_GOLD),
    "hubble-invert": PictureSpec("hubble_deep_field", (0.0, 0.0, 0.6, 0.6), "invert", _BLACK),
    "rocket": PictureSpec("rocket", frame=_WHITE),
    "rocket-launch": PictureSpec("rocket", (0.3, 0.0, 0.75, 1.0), "warm", _DARK),
    "retina": PictureSpec("retina", frame=_BLACK),
    "retina-swap": PictureSpec("retina", (0.1, 0.1, 0.9, 0.9), "swap", _WHITE),
    "cell": PictureSpec("cell", frame=_DARK),
    "cell-sepia": PictureSpec("cell", (0.0, 0.2, 1.0, 0.8), "sepia", _GOLD),
    "grass": PictureSpec("grass", colour="warm", frame=_DARK),
    "grass-poster": PictureSpec("grass", (0.0, 0.0, 1.0, 0.5), "poster", _BLACK),
}


def picture_aspect(name: str) -> float:
    """Width / height of a picture material ("picture-..."), so its box keeps proportions."""
    h, w = PICTURES[name.removeprefix("picture-")].image().shape[:2]
    return w / h


def _framed(spec: PictureSpec) -> Maker:
    def make(rng):
        img = spec.image()
        h, w = img.shape[:2]
        tw, th = (256, 128) if w > 1.4 * h else (128, 256) if h > 1.4 * w else (256, 256)
        out = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA)
        b = 9
        out[:b], out[-b:], out[:, :b], out[:, -b:] = (spec.frame,) * 4
        out[b:b + 2, b:-b] *= 0.6  # a thin shadow line inside the frame
        out[b:-b, b:b + 2] *= 0.6
        return out
    return make


# ---------------------------------------------------------------- the library

def _library() -> tuple[Material, ...]:
    m = Material
    walls = [
        m("paint-white", "wall", (1.0, 1.0), _paint((226, 224, 216))),
        m("paint-cream", "wall", (1.0, 1.0), _paint((232, 218, 182))),
        m("paint-sage", "wall", (1.0, 1.0), _paint((160, 180, 150))),
        m("paint-blue", "wall", (1.0, 1.0), _paint((140, 170, 200))),
        m("paint-grey", "wall", (1.0, 1.0), _paint((165, 165, 168))),
        m("paint-terracotta", "wall", (1.0, 1.0), _paint((196, 120, 90))),
        m("stripes-green", "wall", (1.0, 1.0),
          _stripes([(200, 215, 190), (120, 150, 110), (230, 230, 210)], [14, 6, 12])),
        m("stripes-blue", "wall", (1.0, 1.0),
          _stripes([(210, 220, 235), (70, 90, 140)], [20, 12])),
        m("stripes-rose", "wall", (1.0, 1.0),
          _stripes([(235, 205, 205), (180, 110, 120), (245, 235, 225), (180, 110, 120)],
                   [24, 4, 32, 4])),
        m("damask-gold", "wall", (0.8, 0.8), _damask((228, 214, 170), (170, 130, 60), 4)),
        m("damask-teal", "wall", (0.8, 0.8), _damask((70, 120, 125), (190, 210, 200), 4)),
        m("dots-grey", "wall", (0.6, 0.6), _dots((215, 215, 210), (90, 90, 95), 6)),
        m("dots-mustard", "wall", (0.6, 0.6), _dots((220, 180, 80), (250, 245, 230), 5)),
        m("brick-red", "wall", (1.0, 1.0), _brick((150, 70, 50), (200, 195, 185))),
        m("brick-white", "wall", (1.0, 1.0), _brick((225, 222, 215), (170, 168, 160))),
        m("concrete-wall", "wall", (1.2, 1.2), _concrete((175, 172, 165), formwork=True)),
        m("panel-oak", "wall", (1.0, 1.0), _planks((170, 120, 75), 8, 1, vertical=True)),
        m("tile-wall-white", "wall", (0.6, 0.6),
          _tiles([(240, 240, 238)], 4, (150, 150, 150))),
        m("tile-wall-mint", "wall", (0.6, 0.6),
          _tiles([(170, 215, 200), (150, 200, 185)], 4, (235, 235, 230))),
    ]
    floors = [
        m("floor-oak", "floor", (1.6, 1.6), _planks((180, 130, 80), 10, 2)),
        m("floor-walnut", "floor", (1.6, 1.6), _planks((105, 70, 45), 10, 2)),
        m("floor-ash", "floor", (1.6, 1.6), _planks((190, 180, 165), 8, 2)),
        m("floor-tile-beige", "floor", (1.2, 1.2),
          _tiles([(215, 200, 175), (205, 190, 165)], 4, (120, 110, 100))),
        m("floor-checker", "floor", (1.2, 1.2),
          _tiles([(235, 235, 230), (40, 40, 45)], 4, (120, 120, 120), checker=True)),
        m("floor-slate", "floor", (1.2, 1.2),
          _tiles([(85, 90, 95), (70, 75, 80), (100, 100, 105)], 3, (50, 50, 50))),
        m("carpet-grey", "floor", (1.0, 1.0), _carpet((120, 122, 126), (70, 70, 75))),
        m("carpet-blue", "floor", (1.0, 1.0), _carpet((60, 80, 125), (120, 140, 180))),
        m("carpet-beige", "floor", (1.0, 1.0), _carpet((190, 175, 150), (140, 120, 100))),
        m("floor-concrete", "floor", (2.0, 2.0), _concrete((140, 138, 132))),
        m("floor-terrazzo", "floor", (1.0, 1.0),
          _terrazzo((190, 185, 175), [(90, 85, 80), (150, 140, 130), (230, 228, 220), (120, 60,
                                                                                     50)])),
        m("carpet-tiles-grey", "floor", (1.0, 1.0), _carpet_tiles((110, 112, 118), (70, 70, 75))),
        m("carpet-tiles-blue", "floor", (1.0, 1.0), _carpet_tiles((60, 75, 115), (110, 130, 170))),
        m("floor-marble", "floor", (1.2, 1.2), _marble((225, 222, 215), (120, 118, 115))),
    ]
    furniture = [
        m("wood-oak", "furniture", (0.8, 0.8), _planks((175, 125, 75), 4, 1, vertical=True)),
        m("wood-walnut", "furniture", (0.8, 0.8), _planks((95, 62, 40), 4, 1, vertical=True)),
        m("wood-white", "furniture", (0.8, 0.8), _paint((235, 233, 228))),
        m("wood-black", "furniture", (0.8, 0.8), _brushed((45, 42, 40))),
        m("fabric-grey", "furniture", (0.5, 0.5), _fabric((120, 120, 125))),
        m("fabric-red", "furniture", (0.5, 0.5), _fabric((150, 45, 40))),
        m("fabric-blue", "furniture", (0.5, 0.5), _fabric((50, 70, 130))),
        m("fabric-green", "furniture", (0.5, 0.5), _fabric((80, 120, 70))),
        m("fabric-mustard", "furniture", (0.5, 0.5), _fabric((200, 150, 50))),
        m("metal-grey", "furniture", (1.0, 1.0), _brushed((160, 162, 165))),
        m("stone-dark", "furniture", (1.0, 1.0), _marble((60, 62, 60), (150, 150, 140))),
        m("stone-light", "furniture", (1.0, 1.0), _marble((220, 215, 205), (150, 140, 130))),
    ]
    fronts = [
        m("books-oak", "front", None, _bookshelf((170, 120, 75), 5)),
        m("books-white", "front", None, _bookshelf((230, 228, 222), 5)),
        m("books-walnut", "front", None, _bookshelf((95, 62, 40), 4)),
        m("cabinet-oak", "front", None, _panel_front((175, 125, 75), 2, 1, (40, 40, 40))),
        m("cabinet-white", "front", None, _panel_front((232, 230, 225), 3, 1, (120, 120, 120))),
        m("drawers-walnut", "front", None, _panel_front((100, 65, 42), 1, 3, (200, 190, 160))),
        m("drawers-white", "front", None, _panel_front((232, 230, 225), 2, 2, (60, 60, 60))),
        m("kitchen-green", "front", None, _panel_front((90, 130, 110), 2, 2, (210, 210, 210))),
        m("wardrobe-oak", "front", None,
          _panel_front((175, 125, 75), 3, 1, (50, 50, 50), w=256, h=512)),
        m("wardrobe-white", "front", None,
          _panel_front((230, 228, 222), 2, 1, (90, 90, 90), w=256, h=512)),
        m("whiteboard", "front", None, _whiteboard()),
        m("pinboard", "front", None, _pinboard()),
        m("screen", "front", None, _screen()),
    ]
    special = [
        m("ceiling", "special", (1.0, 1.0), _paint((240, 240, 236))),
        m("door-frame", "special", (1.0, 1.0), _paint((238, 236, 230))),
        m("lamp", "special", (1.0, 1.0), lambda rng: np.full((8, 8, 3), 255.0), emissive=True),
    ]
    pictures = [m(f"picture-{k}", "picture", None, _framed(v)) for k, v in PICTURES.items()]
    return tuple(walls + floors + furniture + fronts + special + pictures)


MATERIALS: tuple[Material, ...] = _library()
_INDEX = {mat.name: i for i, mat in enumerate(MATERIALS)}


def material_names(kind: str) -> list[str]:
    """All material names of one kind (wall, floor, furniture, front, picture, special)."""
    return [mat.name for mat in MATERIALS if mat.kind == kind]


def texture_id(name: str) -> int:
    """The material's index in `MATERIALS` (and in the atlas)."""
    try:
        return _INDEX[name]
    except KeyError:
        raise ValueError(f"unknown material {name!r}") from None


@functools.cache
def texture_image(name: str) -> Image:
    """The material's texture as (h, w, 3) uint8 RGB; h and w are powers of two."""
    mat = MATERIALS[texture_id(name)]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    return np.clip(mat.make(rng), 0, 255).round().astype(np.uint8)


@dataclass(frozen=True)
class TextureAtlas:
    """All textures and their mip levels in one flat (texels, 3) uint8 array.

    Texture m at mip level l starts at offset[m, l] and is width[m, l] x height[m, l]
    (levels past a texture's last one repeat the last). emissive[m] marks light sources.
    """

    texels: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray
    emissive: np.ndarray

    @property
    def levels(self) -> int:
        return self.offset.shape[1]


MIP_LEVELS = 7


def _mip_chain(img: np.ndarray) -> list[np.ndarray]:
    """Level 0 and its halvings (box filter) down to 4 px, repeating the last to MIP_LEVELS."""
    chain = [img]
    while len(chain) < MIP_LEVELS and min(chain[-1].shape[:2]) >= 8:
        h, w = chain[-1].shape[:2]
        chain.append(cv2.resize(chain[-1], (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return chain + [chain[-1]] * (MIP_LEVELS - len(chain))


@functools.cache
def atlas() -> TextureAtlas:
    n = len(MATERIALS)
    offset, width, height = (np.zeros((n, MIP_LEVELS), np.int64) for _ in range(3))
    chunks, start = [], 0
    for m, mat in enumerate(MATERIALS):
        chain = _mip_chain(texture_image(mat.name))
        for level, img in enumerate(chain):
            if level > 0 and img is chain[level - 1]:
                offset[m, level] = offset[m, level - 1]
            else:
                chunks.append(img.reshape(-1, 3))
                offset[m, level], start = start, start + img.shape[0] * img.shape[1]
            height[m, level], width[m, level] = img.shape[:2]
    emissive = np.array([mat.emissive for mat in MATERIALS])
    return TextureAtlas(np.concatenate(chunks), offset, width, height, emissive)
