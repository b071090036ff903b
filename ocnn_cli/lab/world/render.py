"""Vectorised ray casting of a scene into equirectangular panoramas and NFoV views.

Every image column (of a panorama or of an upright pinhole view) looks along one horizontal
heading, and all its pixels share that heading and differ only in slope. So the renderer
first intersects each column's horizontal ray with all box footprints (a 2-D slab test,
columns x boxes), keeps the nearest full-height wall and the lower boxes in front of it, and
only then tests each pixel against those few boxes' height ranges. Shading: ambient plus
Lambert from the point lights of the room the surface belongs to, with distance falloff
(no shadows); textures are sampled per face in metres, from the mip level that matches the
pixel footprint. Geometry conventions: docs/CONVENTIONS.md.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ocnn_cli.lab.world import textures
from ocnn_cli.lab.world.geometry import BOX_KINDS, CEILING
from ocnn_cli.lab.world.protocol import PANORAMA_SIZE
from ocnn_cli.lab.world.scenes import Scene

CAMERA_HEIGHT = 1.2
LIGHT_JITTER = (0.1, 0.4)  # Appearance.random: range of the per-lamp spread
AMBIENT_CHANGE = (0.75, 1.25)  # Appearance.random: range of the relative ambient level
PIXELS_PER_CHUNK = 131_072  # pixels shaded per step: small enough to stay in cache


@dataclass(frozen=True)
class Appearance:
    """A change of look between mapping and query time; None means the canonical look.

    gain scales all light, ambient the ambient (indirect) light on top of that, tint the RGB
    channels, height offsets the camera (metres), noise is the sensor noise std in grey
    levels (0..255), light_jitter the relative spread of each lamp's own intensity (lamps
    age and dim differently), and seed fixes the noise and the jitter.
    """

    gain: float = 1.0
    ambient: float = 1.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    height: float = 0.0
    noise: float = 0.0
    light_jitter: float = 0.0
    seed: int = 0

    @classmethod
    def random(cls, rng: np.random.Generator) -> Appearance:
        """A query-time change: gain 0.6-1.4, tint +-15%, height +-5 cm, noise 2-6 levels."""
        return cls(
            gain=float(rng.uniform(0.6, 1.4)),
            ambient=float(rng.uniform(AMBIENT_CHANGE[0], AMBIENT_CHANGE[1])),
            tint=tuple(float(t) for t in rng.uniform(0.85, 1.15, 3)),
            height=float(rng.uniform(-0.05, 0.05)),
            noise=float(rng.uniform(2.0, 6.0)),
            light_jitter=float(rng.uniform(LIGHT_JITTER[0], LIGHT_JITTER[1])),
            seed=int(rng.integers(2**31)),
        )


Appearances = Appearance | Sequence[Appearance | None] | None


# ---------------------------------------------------------------- scene tables

GRID = 0.05  # metres per cell of the room lookup grid
_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]],
                    np.float32)
_LIGHT_REACH = 6.0  # direct light = colour * cos / (d * (1 + d^2 / reach))
AMBIENT = 0.5  # ambient (bounce) light relative to a lamp's colour


@dataclass(frozen=True)
class _Atlas:
    """textures.atlas() as tensors, shared by all scenes."""

    texels: torch.Tensor  # (3, T) uint8 planes
    slots: torch.Tensor  # (3, M * levels) offset, width, height of every mip level
    emissive: torch.Tensor  # (M,) bool
    levels: int


@functools.cache
def _atlas() -> _Atlas:
    atl = textures.atlas()
    slots = np.stack([atl.offset.reshape(-1), atl.width.reshape(-1), atl.height.reshape(-1)])
    return _Atlas(torch.from_numpy(np.ascontiguousarray(atl.texels.T)),
                  torch.from_numpy(slots.astype(np.int64)), torch.from_numpy(atl.emissive),
                  atl.levels)


@dataclass(frozen=True)
class _Tables:
    """A scene as lookup tables for the renderer.

    surfaces: one column per box face (box * 6 + face), then one per room floor, then one
    per room ceiling; rows tex, room, u0, su, v0, sv, texels per metre, nx, ny, nz. Tables
    are attribute-major so that a gather gives one contiguous array per attribute.
    """

    boxes: torch.Tensor  # (B, 6)
    full: torch.Tensor  # (B,) full-height walls
    surfaces: torch.Tensor  # (10, 6B + 2R)
    n_faces: int  # 6B
    n_rooms: int
    grid: torch.Tensor  # (gy * gx,) room index of every floor cell, row-major
    grid_shape: tuple[int, int]
    grid_origin: tuple[float, float]
    lights: torch.Tensor  # (L, 4, R) position and intensity per lamp (0 if absent)
    lamp_rgb: torch.Tensor  # (3, R) the colour of a room's lamps, max channel 1
    ambient: torch.Tensor  # (3, R) ambient RGB
    atlas: _Atlas


def _surface_rows(tex: np.ndarray, room: np.ndarray, uv: np.ndarray, normal: np.ndarray,
                  atl: textures.TextureAtlas) -> np.ndarray:
    dens = np.maximum(np.abs(uv[:, 1]) * atl.width[tex, 0], np.abs(uv[:, 3]) * atl.height[tex, 0])
    return np.column_stack([tex, room, uv, dens, normal]).astype(np.float32)


def _tiling_uv(name: str) -> np.ndarray:
    size = textures.MATERIALS[textures.texture_id(name)].size_m
    return np.array([0.0, 1.0 / size[0], 0.0, 1.0 / size[1]], np.float32)


def _room_grid(scene: Scene) -> tuple[np.ndarray, tuple[float, float]]:
    """Room index per 5 cm cell; interiors grown by 7 cm so walls and doorways have a room."""
    x0, y0, x1, y1 = scene.bounds
    grid = np.zeros((int((y1 - y0) / GRID) + 2, int((x1 - x0) / GRID) + 2), np.int64)
    for room in reversed(scene.rooms):  # the first matching room wins
        rx0, ry0, rx1, ry1 = room.rect
        i0, i1 = int((ry0 - 0.07 - y0) / GRID), int(np.ceil((ry1 + 0.07 - y0) / GRID))
        j0, j1 = int((rx0 - 0.07 - x0) / GRID), int(np.ceil((rx1 + 0.07 - x0) / GRID))
        grid[max(i0, 0):i1, max(j0, 0):j1] = room.index
    return grid, (x0, y0)


@functools.lru_cache(maxsize=32)
def _tables(scene: Scene) -> _Tables:
    atl = textures.atlas()
    boxes = scene.boxes
    n_box, n_room = len(boxes), len(scene.rooms)
    faces = _surface_rows(scene.face_tex.reshape(-1), np.repeat(scene.box_room, 6),
                          scene.face_uv.reshape(-1, 4), np.tile(_NORMALS, (n_box, 1)), atl)
    floor_tex = np.array([textures.texture_id(r.floor) for r in scene.rooms])
    floors = _surface_rows(floor_tex, np.arange(n_room),
                           np.stack([_tiling_uv(r.floor) for r in scene.rooms]),
                           np.tile(_NORMALS[5], (n_room, 1)), atl)
    ceilings = _surface_rows(np.full(n_room, textures.texture_id("ceiling")), np.arange(n_room),
                             np.tile(_tiling_uv("ceiling"), (n_room, 1)),
                             np.tile(_NORMALS[4], (n_room, 1)), atl)
    n_lights = max(len(r.lights) for r in scene.rooms)
    lights = np.zeros((n_room, n_lights, 4), np.float32)
    room_rgb = np.array([r.lights[0].colour for r in scene.rooms], np.float32)  # one per room
    peak = room_rgb.max(axis=1)
    for r in scene.rooms:
        for i, light in enumerate(r.lights):
            lights[r.index, i, :3] = light.position
            lights[r.index, i, 3] = peak[r.index] / math.sqrt(len(r.lights))
    grid, grid_origin = _room_grid(scene)
    t = torch.from_numpy
    return _Tables(
        boxes=t(boxes.copy()),
        full=t((boxes[:, 2] <= 0.0) & (boxes[:, 5] >= CEILING)
               & (scene.box_kind == BOX_KINDS.index("wall"))),
        surfaces=t(np.ascontiguousarray(np.concatenate([faces, floors, ceilings]).T)),
        n_faces=6 * n_box,
        n_rooms=n_room,
        grid=t(grid.reshape(-1)),
        grid_shape=grid.shape,
        grid_origin=grid_origin,
        lights=t(np.ascontiguousarray(lights.transpose(1, 2, 0))),
        lamp_rgb=t(np.ascontiguousarray((room_rgb / peak[:, None]).T)),
        ambient=t(np.ascontiguousarray(AMBIENT * room_rgb.T)),
        atlas=_atlas(),
    )


# ---------------------------------------------------------------- ray casting


def _column_hits(tb: _Tables, origin: torch.Tensor, dirs: torch.Tensor):
    """Per column: the nearest full-height wall and the lower boxes in front of it.

    origin (N, 2), dirs (N, C, 2) -> wall_t, wall_face (N, C, 1) with wall_face the surface
    row, and candidates t0, t1, z0, z1, surface row of the entry side (N, C, K).
    """
    b = tb.boxes
    d = torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    inv = 1.0 / d
    ox, oy = origin[:, None, None, 0], origin[:, None, None, 1]
    ix, iy = inv[..., 0:1], inv[..., 1:2]
    ax, bx = (b[:, 0] - ox) * ix, (b[:, 3] - ox) * ix
    ay, by = (b[:, 1] - oy) * iy, (b[:, 4] - oy) * iy
    xn, xf = torch.minimum(ax, bx), torch.maximum(ax, bx)
    yn, yf = torch.minimum(ay, by), torch.maximum(ay, by)
    t_in, t_out = torch.maximum(xn, yn), torch.minimum(xf, yf)
    hit = t_out > t_in.clamp(min=0.0)
    side = torch.where(xn > yn, (d[..., 0:1] < 0).long(), 2 + (d[..., 1:2] < 0).long())
    row = torch.arange(len(b)) * 6 + side  # surface row of the face the ray enters by
    inf = torch.tensor(float("inf"))
    wall_t, wall_box = torch.where(hit & tb.full, t_in, inf).min(dim=-1, keepdim=True)
    wall_face = row.gather(-1, wall_box)
    cand = hit & ~tb.full & (t_in < wall_t)
    k = int(cand.sum(dim=-1).max()) if cand.any() else 0
    t0, box = torch.topk(torch.where(cand, t_in, inf), k, dim=-1, largest=False, sorted=True)
    return wall_t, wall_face, (t0.clamp(min=0.0), t_out.gather(-1, box), b[:, 2][box],
                               b[:, 5][box], row.gather(-1, box))


def _gather(table: torch.Tensor, idx: torch.Tensor) -> list[torch.Tensor]:
    """Rows of an attribute-major table (A, n) at idx: A arrays shaped like idx.

    One 1-D index_select per attribute is several times faster than advanced indexing.
    """
    flat = idx.reshape(-1)
    return [row.index_select(0, flat).view(idx.shape) for row in table]


def _first_candidate(cands, height: torch.Tensor, inv_s: torch.Tensor):
    """Nearest candidate hit per pixel, (n, C, H): t (inf if none), slot, and whether the ray
    enters by the side (else by the top or bottom face).

    Slot k is tested only on the columns that have more than k candidates, so the cost
    follows the real number of candidates, not the largest one.
    """
    t0, t1, z0, z1, _ = cands
    n, cols, k_max = t0.shape
    rows = inv_s.shape[-1]
    count = (t0 < float("inf")).sum(dim=-1).reshape(-1)
    per_slot = [c.reshape(n * cols, k_max).T.contiguous() for c in (t0, t1, z0, z1)]
    h = height.repeat_interleave(cols)
    per_column_slopes = inv_s.shape[0] > 1
    best = torch.full((n * cols, rows), float("inf"))
    slot = torch.zeros((n * cols, rows), dtype=torch.long)
    for k in range(k_max):
        idx = torch.nonzero(count > k)[:, 0]
        c0, c1, lo, hi = (c[k].index_select(0, idx)[:, None] for c in per_slot)
        s = inv_s.index_select(0, idx % cols) if per_column_slopes else inv_s
        hk = h.index_select(0, idx)[:, None]
        a, c = (lo - hk) * s, (hi - hk) * s
        th = torch.maximum(c0, torch.minimum(a, c))
        th = torch.where(th <= torch.minimum(c1, torch.maximum(a, c)), th, float("inf"))
        if k == 0:
            best.index_copy_(0, idx, th)
            continue
        cur = best.index_select(0, idx)
        better = th < cur
        best.index_copy_(0, idx, torch.where(better, th, cur))
        slot.index_copy_(0, idx, torch.where(better, k, slot.index_select(0, idx)))
    best, slot = best.view(n, cols, rows), slot.view(n, cols, rows)
    side = t0.gather(-1, slot) >= best
    return best, slot, side


def _sample(tb: _Tables, tex: torch.Tensor, u: torch.Tensor, v: torch.Tensor,
            level: torch.Tensor) -> list[torch.Tensor]:
    atl = tb.atlas
    off, w, h = _gather(atl.slots, tex * atl.levels + level)
    col = torch.minimum(((u - torch.floor(u)) * w).long(), w - 1)
    row = torch.minimum(((torch.floor(v) + 1.0 - v) * h).long(), h - 1)
    return _gather(atl.texels, off + row * w + col)


def _shade_chunk(tb: _Tables, origin, height, dirs, s, inv_s, pixel_angle, light_gain,
                 wall, cands) -> torch.Tensor:
    """Colours (n, C, H, 3) in 0..1 (before tint and noise) for one chunk of poses.

    s, inv_s: slopes (C or 1, H); light_gain (n, R, L + 1).
    """
    wall_t, wall_face = wall
    n = len(origin)
    h = height[:, None, None]
    t_plane = torch.where(s < 0, -h, CEILING - h) * inv_s  # (n, C or 1, H)
    t = torch.minimum(t_plane, wall_t)
    surface = wall_face.expand(t.shape)
    is_plane = t_plane <= wall_t
    if cands[0].shape[-1]:
        t_cand, slot, side = _first_candidate(cands, height, inv_s)
        k_face = cands[4].gather(-1, slot)
        horizontal = k_face - k_face % 6 + torch.where(s < 0, 5, 4)
        is_cand = t_cand <= t
        surface = torch.where(is_cand, torch.where(side, k_face, horizontal), surface)
        is_plane &= ~is_cand
        t = torch.minimum(t, t_cand)

    dx, dy = dirs[..., 0:1], dirs[..., 1:2]  # (n, C, 1)
    px = torch.addcmul(origin[:, 0, None, None], t, dx)
    py = torch.addcmul(origin[:, 1, None, None], t, dy)
    pz = torch.addcmul(h, t, s)
    gy_n, gx_n = tb.grid_shape
    gx = ((px - tb.grid_origin[0]) * (1 / GRID)).long().clamp_(0, gx_n - 1)
    gy = ((py - tb.grid_origin[1]) * (1 / GRID)).long().clamp_(0, gy_n - 1)
    (plane_room,) = _gather(tb.grid[None], gy * gx_n + gx)
    plane_row = plane_room + (tb.n_faces + tb.n_rooms * (s >= 0).long())
    tex, room, u0, su, v0, sv, dens, nx, ny, nz = _gather(
        tb.surfaces, torch.where(is_plane, plane_row, surface))
    tex, room = tex.long(), room.long()

    # texture coordinates, pixel footprint and mip level
    u = (torch.where(nx != 0, py, px) - u0) * su
    v = (torch.where(nz == 0, pz, py) - v0) * sv
    stretch2 = 1.0 + s * s
    cos = (nx * dx + ny * dy + nz * s).abs_().clamp_(min=0.3 * torch.sqrt(stretch2))
    footprint = t * stretch2 * (pixel_angle / math.sqrt(2.0)) * dens / cos
    level = torch.frexp(footprint).exponent.clamp_(0, tb.atlas.levels - 1).long()
    albedo = _sample(tb, tex, u, v, level)

    # light: ambient + Lambert from the room's lights, no shadows
    rx, ry, rz = px + 0.02 * nx, py + 0.02 * ny, pz + 0.02 * nz
    gains = light_gain.reshape(-1, light_gain.shape[-1]).T.contiguous()  # (L + 1, n * R)
    pose_room = room + (torch.arange(n) * tb.n_rooms)[:, None, None]
    pose_gains = _gather(gains, pose_room)
    direct = torch.zeros_like(rx)  # all lamps of a room share one colour
    for i in range(tb.lights.shape[0]):
        lx, ly, lz, power = _gather(tb.lights[i], room)
        lx, ly, lz = lx - rx, ly - ry, lz - rz
        d2 = lx * lx + ly * ly + lz * lz
        lam = (nx * lx + ny * ly + nz * lz).clamp_(min=0.0)
        direct += pose_gains[i] * power * lam * torch.rsqrt(d2) / (1.0 + d2 * (1 / _LIGHT_REACH))
    (lamp,) = _gather(tb.atlas.emissive[None], tex)
    if lamp.any():  # the lamp shades glow in their own colour
        direct = torch.where(lamp, sum(pose_gains[:-1]) / (len(pose_gains) - 1), direct)
    ambient = _gather(tb.ambient, room)
    lamp_rgb = _gather(tb.lamp_rgb, room)
    light = [torch.where(lamp, 0.0, a * pose_gains[-1]).addcmul_(direct, c)
             for a, c in zip(ambient, lamp_rgb, strict=True)]
    scale = 1.0 / 255.0
    return torch.stack([a * (c * scale) for a, c in zip(albedo, light, strict=True)], dim=-1)


def _appearances(appearance: Appearances, n: int) -> list[Appearance]:
    if appearance is None or isinstance(appearance, Appearance):
        return [appearance or Appearance()] * n
    out = [a or Appearance() for a in appearance]
    if len(out) != n:
        raise ValueError(f"{len(out)} appearances for {n} poses")
    return out


def _light_gains(scene: Scene, looks: list[Appearance]) -> torch.Tensor:
    """(N, R, L + 1): each lamp's gain per pose and room, then the ambient gain."""
    n_lights = max(len(r.lights) for r in scene.rooms)
    gains = np.ones((len(looks), len(scene.rooms), n_lights + 1), np.float32)
    for i, a in enumerate(looks):
        gains[i] = a.gain
        if a.light_jitter:
            rng = np.random.default_rng(a.seed)
            gains[i, :, :n_lights] *= 1.0 + a.light_jitter * rng.uniform(-1, 1,
                                                                         (len(scene.rooms),
                                                                          n_lights))
        gains[i, :, n_lights] *= a.ambient
    return torch.from_numpy(gains)


COLUMN_CHUNK = 16  # poses per column-stage step


def _render(scene: Scene, poses: np.ndarray, headings: np.ndarray, slopes: np.ndarray,
            pixel_angle: float, appearance: Appearances) -> np.ndarray:
    """headings (N, C) radians, slopes (C or 1, H) -> (N, H, C, 3) uint8."""
    tb = _tables(scene)
    looks = _appearances(appearance, len(poses))
    origin = torch.from_numpy(poses[:, :2].astype(np.float32))
    height = torch.tensor([CAMERA_HEIGHT + a.height for a in looks], dtype=torch.float32)
    dirs = torch.from_numpy(np.stack([np.sin(headings), np.cos(headings)], -1).astype(np.float32))
    s = torch.from_numpy(slopes.astype(np.float32))
    s = torch.where(s.abs() < 1e-6, torch.full_like(s, 1e-6), s)
    inv_s = 1.0 / s
    gains = _light_gains(scene, looks)
    n_cols, n_rows = headings.shape[1], slopes.shape[1]
    out = np.empty((len(poses), n_rows, n_cols, 3), np.uint8)
    with torch.inference_mode():
        for start in range(0, len(poses), COLUMN_CHUNK):
            stop = min(start + COLUMN_CHUNK, len(poses))
            wall_t, wall_face, cands = _column_hits(tb, origin[start:stop], dirs[start:stop])
            step = max(1, PIXELS_PER_CHUNK // (n_rows * n_cols))
            for i in range(0, stop - start, step):
                part = slice(i, min(i + step, stop - start))
                sl = slice(start + part.start, start + part.stop)
                colour = _shade_chunk(tb, origin[sl], height[sl], dirs[sl], s, inv_s,
                                      pixel_angle, gains[sl], (wall_t[part], wall_face[part]),
                                      tuple(c[part] for c in cands))
                out[sl] = _finish(colour, looks[sl]).transpose(0, 2, 1, 3)
    return out


def _finish(colour: torch.Tensor, looks: list[Appearance]) -> np.ndarray:
    """Apply tint and sensor noise (gain is already in the lights), quantise to uint8."""
    tint = torch.tensor([a.tint for a in looks], dtype=torch.float32)[:, None, None, :]
    img = colour * (tint * 255.0)
    for i, a in enumerate(looks):
        if a.noise > 0:
            g = torch.Generator().manual_seed(a.seed)
            img[i] += torch.randn(img[i].shape, generator=g) * a.noise
    return img.clamp(0.0, 255.0).round().to(torch.uint8).numpy()


def _check_poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, np.float64)
    if poses.ndim == 1:
        poses = poses[None]
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(f"poses must be (N, 3) x, y, yaw_deg; got shape {poses.shape}")
    return poses


def render_panoramas(scene: Scene, poses: np.ndarray, size: tuple[int, int] = PANORAMA_SIZE,
                     appearance: Appearances = None) -> np.ndarray:
    """Equirectangular panoramas (N, H, W, 3) uint8 at poses (N, 3) = x, y, yaw_deg.

    Column c looks at heading yaw + c * 360 / W, row r at elevation 90 - (r + 0.5) * 180 / H.
    appearance: None (canonical), one Appearance for all, or one per pose.
    """
    poses = _check_poses(poses)
    h, w = size
    if w != 2 * h or h < 2:
        raise ValueError(f"panorama size must be H x 2H, got {h}x{w}")
    # whole-column yaws give exactly the same headings as the rolled columns
    cols = np.mod(poses[:, 2:3] / 360.0 * w + np.arange(w)[None, :], w)
    headings = cols * (2 * np.pi / w)
    elevation = np.pi / 2 - (np.arange(h) + 0.5) * np.pi / h
    slopes = np.tan(elevation)[None, :]
    return _render(scene, poses, headings, slopes, np.pi / h, appearance)


def render_nfov(scene: Scene, poses: np.ndarray, size: int = 256,
                appearance: Appearances = None) -> np.ndarray:
    """The four 90-degree pinhole views at yaw + 0, 90, 180, 270: (N, 4, S, S, 3) uint8."""
    poses = _check_poses(poses)
    if size < 2:
        raise ValueError(f"NFoV size must be at least 2, got {size}")
    f = size / 2
    x = np.arange(size) + 0.5 - f
    ray = np.hypot(f, x)
    cols = np.concatenate([np.degrees(np.arctan2(x, f)) + 90 * v for v in range(4)])
    headings = np.radians(poses[:, 2:3] + cols[None, :])
    y = np.arange(size) + 0.5 - f
    slopes = np.tile(-y[None, :] / ray[:, None], (4, 1))
    img = _render(scene, poses, headings, slopes, 1.0 / f, appearance)
    return np.ascontiguousarray(img.reshape(len(poses), size, 4, size, 3).transpose(0, 2, 1, 3, 4))
