"""Procedural, tileable, multi-scale textures and a mip-mapped atlas sampled with one `cv2.remap` per level.

Why an atlas: every surface of the synthetic street samples its own texture at its own level of detail, and packing
all textures and all their mip levels into one image lets a whole frame be textured with two remaps (trilinear
filtering) instead of a Python loop over surfaces. Mip levels are 2x2 box averages, so a level never holds
frequencies above its own Nyquist limit: choosing the level from the pixel footprint keeps the rendering free of
aliasing, which the photometric warp checks downstream rely on.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

TILE = 1024          # texels per side of every level-0 texture (a power of two, so mips halve exactly)
_PAD = 2             # wrapped border copied around each level so bilinear reads never cross into a neighbour


def periodic_noise(rng: np.random.Generator, cells: int, size: int = TILE) -> np.ndarray:
    """Tileable value noise: a `cells` x `cells` random grid, bicubically upsampled to (size, size) float32 in ~[-1, 1].

    The grid is wrap-padded before the resize, so the result tiles seamlessly (integer scale factor)."""
    grid = rng.uniform(-1.0, 1.0, (cells, cells)).astype(np.float32)
    if cells >= size:
        return grid[:size, :size]
    scale = size // cells
    padded = np.pad(grid, 2, mode="wrap")
    up = cv2.resize(padded, ((cells + 4) * scale, (cells + 4) * scale), interpolation=cv2.INTER_CUBIC)
    return up[2 * scale:2 * scale + size, 2 * scale:2 * scale + size]


def fbm(rng: np.random.Generator, base: int = 4, top: int = TILE, gain: float = 0.7, size: int = TILE) -> np.ndarray:
    """Fractal sum of value-noise octaves from `base` to `top` cells per tile, amplitude x`gain` per octave.

    Returns (size, size) float32, zero mean, unit standard deviation. gain ~0.7 keeps contrast at every scale, so
    some texture is visible at pixel scale whatever the distance."""
    out = np.zeros((size, size), np.float32)
    amp, cells = 1.0, base
    while cells <= top:
        out += amp * periodic_noise(rng, cells, size)
        amp *= gain
        cells *= 2
    out -= out.mean()
    return out / (out.std() + 1e-6)


def _to_uint8(rgb: np.ndarray) -> np.ndarray:
    return np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _mix(base: tuple[float, float, float], field: np.ndarray, contrast: float) -> np.ndarray:
    """Colour `base` modulated by `field` (H, W) -> (H, W, 3) float32."""
    return np.asarray(base, np.float32)[None, None, :] * (1.0 + contrast * field[..., None])


def road_texture(rng: np.random.Generator, texel: float) -> np.ndarray:
    """Asphalt: fine grain, patches and cracks, dashed lane markings. (TILE, TILE, 3) uint8."""
    grain = fbm(rng, 64, TILE, 0.8)
    patches = fbm(rng, 4, 64, 0.6)
    img = _mix((0.36, 0.36, 0.37), 0.18 * grain + 0.12 * patches, 1.0)
    # Lane lines 1.8 m either side of x = 0 (texture u runs along world x), dashed along z.
    u = np.arange(TILE) * texel
    v = np.arange(TILE) * texel
    period = TILE * texel / 2.0
    dashes = (np.mod(v, period) < 0.35 * period)[:, None]
    for x_line in (1.8, TILE * texel - 1.8):
        line = (np.abs(u - x_line) < 0.07)[None, :] & dashes
        img[line] = 0.85 + 0.05 * grain[line][:, None]
    return _to_uint8(img)


def paving_texture(rng: np.random.Generator) -> np.ndarray:
    """Sidewalk: square slabs with dark joints and per-slab tone. (TILE, TILE, 3) uint8."""
    slab = 32
    tones = rng.uniform(-0.12, 0.12, (TILE // slab, TILE // slab)).astype(np.float32)
    tone = np.kron(tones, np.ones((slab, slab), np.float32))
    joints = np.ones((TILE, TILE), np.float32)
    joints[np.arange(TILE) % slab < 2, :] = 0.55
    joints[:, np.arange(TILE) % slab < 2] = 0.55
    img = _mix((0.58, 0.55, 0.5), tone + 0.12 * fbm(rng, 16, TILE, 0.75), 1.0) * joints[..., None]
    return _to_uint8(img)


def facade_texture(rng: np.random.Generator, wall: tuple[float, float, float], cols: int, floors: int,
                   bricks: bool) -> np.ndarray:
    """Building wall: brick or plaster material with a grid of framed windows. (TILE, TILE, 3) uint8.

    Texture u runs along the street (world z), v downwards (world y)."""
    material = fbm(rng, 8, TILE, 0.72)
    img = _mix(wall, 0.22 * material, 1.0)
    if bricks:
        row = np.arange(TILE) // 8                                       # 8-texel brick courses
        shift = (row % 2) * 8
        mortar_h = (np.arange(TILE) % 8 < 1)[:, None]
        mortar_v = ((np.arange(TILE)[None, :] + shift[:, None]) % 16) < 1
        img[mortar_h | mortar_v] *= 0.72
    cw, fh = TILE // cols, TILE // floors            # cols, floors: powers of two, so the tile wraps
    uu = np.arange(TILE) % cw
    vv = np.arange(TILE) % fh
    lit = rng.uniform(0.0, 1.0, (floors, cols)) < 0.25
    glass = fbm(rng, 16, 256, 0.6)
    wx0, wx1 = int(0.25 * cw), int(0.75 * cw)
    wy0, wy1 = int(0.25 * fh), int(0.75 * fh)
    inside = ((uu >= wx0) & (uu < wx1))[None, :] & ((vv >= wy0) & (vv < wy1))[:, None]
    frame = ((uu >= wx0 - 3) & (uu < wx1 + 3))[None, :] & ((vv >= wy0 - 3) & (vv < wy1 + 3))[:, None] & ~inside
    lit_px = np.kron(lit, np.ones((fh, cw), bool))
    img[frame] = 0.85
    glass_rgb = _mix((0.16, 0.2, 0.26), 0.5 * glass, 1.0)
    glass_rgb[lit_px] = _mix((0.75, 0.68, 0.45), 0.25 * glass, 1.0)[lit_px]
    img[inside] = glass_rgb[inside]
    # Window bars split each window into four panes: sharp edges at a smaller scale.
    bar = (((uu == (wx0 + wx1) // 2) | (uu == (wx0 + wx1) // 2 + 1))[None, :] & inside) | \
          (((vv == (wy0 + wy1) // 2) | (vv == (wy0 + wy1) // 2 + 1))[:, None] & inside)
    img[bar] = 0.8
    return _to_uint8(img)


def panel_texture(rng: np.random.Generator) -> np.ndarray:
    """Vehicles, kiosks, poles: corrugated panels, rivets, decals. (TILE, TILE, 3) uint8."""
    grain = fbm(rng, 16, TILE, 0.75)
    img = _mix((0.55, 0.55, 0.58), 0.2 * grain, 1.0)
    for _ in range(40):                                                   # decals: random coloured rectangles
        x, y = rng.integers(0, TILE - 120, 2)
        w, h = rng.integers(20, 120, 2)
        img[y:y + h, x:x + w] = rng.uniform(0.1, 0.95, 3).astype(np.float32) * (1 + 0.2 * grain[y:y + h, x:x + w,
                                                                                                  None])
    ridges = 0.85 + 0.15 * np.cos(np.arange(TILE) * (2 * np.pi / 12.0)).astype(np.float32)
    img *= ridges[None, :, None]                                          # corrugation over decals too: no flat patch
    return _to_uint8(img)


def sky_texture(rng: np.random.Generator) -> np.ndarray:
    """The far backdrop, indexed by direction: u = azimuth over 2 pi, v = elevation from +90 deg (top) to -90 deg.

    A distant skyline (blocky silhouettes) under clouds, with a haze band: textured, but smooth at pixel scale so
    that its small parallax error (it stands in for an infinitely far scene at a finite depth) stays invisible."""
    v = (np.arange(TILE, dtype=np.float32)[:, None] + 0.5) / TILE          # 0 top .. 1 bottom
    clouds = fbm(rng, 4, 256, 0.72)
    img = _mix((0.55, 0.68, 0.86), 0.3 * clouds, 1.0) * (0.8 + 0.4 * v[..., None])
    heights = np.kron(rng.uniform(0.02, 0.09, TILE // 16), np.ones(16)).astype(np.float32)
    heights = cv2.blur(heights[None, :], (5, 1), borderType=cv2.BORDER_WRAP)[0]
    skyline = (0.5 - v) < heights[None, :]
    city = _mix((0.45, 0.44, 0.48), 0.35 * fbm(rng, 16, 256, 0.6), 1.0)
    img[skyline] = city[skyline]
    return _to_uint8(img)


def mip_chain(img: np.ndarray) -> list[np.ndarray]:
    """Box-filtered mip levels of a (S, S, 3) uint8 tile down to 1x1 (S a power of two)."""
    levels = [img]
    while levels[-1].shape[0] > 1:
        s = levels[-1].shape[0] // 2
        levels.append(cv2.resize(levels[-1], (s, s), interpolation=cv2.INTER_AREA))
    return levels


@dataclass
class TextureAtlas:
    """All textures with all mip levels in one image; look-up tables give each (texture, level) block.

    image: (Ha, Wa, 3) uint8. x0, y0, size: (T, L) float32 — top-left corner and side of level l of texture t.
    texel: (T,) float32, world units (metres, or radians for the sky) per level-0 texel."""
    image: np.ndarray
    x0: np.ndarray
    y0: np.ndarray
    size: np.ndarray
    texel: np.ndarray

    @property
    def levels(self) -> int:
        return int(self.x0.shape[1])

    @classmethod
    def build(cls, tiles: list[np.ndarray], texel: list[float]) -> "TextureAtlas":
        chains = [mip_chain(t) for t in tiles]
        n_levels = len(chains[0])
        block_w = TILE + _PAD + TILE // 2 + _PAD
        stack_h = sum(level.shape[0] + _PAD for level in chains[0][1:])    # smaller levels stacked in a column
        image = np.zeros((max(TILE + _PAD, stack_h), block_w * len(tiles), 3), np.uint8)
        x0 = np.zeros((len(tiles), n_levels), np.float32)
        y0 = np.zeros_like(x0)
        size = np.zeros_like(x0)
        for t, chain in enumerate(chains):
            bx, y = t * block_w, 0
            for lvl, level in enumerate(chain):
                s = level.shape[0]
                x = bx if lvl == 0 else bx + TILE + _PAD
                yy = 0 if lvl == 0 else y
                image[yy:yy + s + _PAD, x:x + s + _PAD] = np.pad(level, ((0, _PAD), (0, _PAD), (0, 0)), mode="wrap")
                x0[t, lvl], y0[t, lvl], size[t, lvl] = x, yy, s
                if lvl > 0:
                    y += s + _PAD
        return cls(image, x0, y0, size, np.asarray(texel, np.float32))

    def _lookup(self, k: np.ndarray, u: np.ndarray, v: np.ndarray, centred: bool = False) -> np.ndarray:
        """Bilinear samples at level-0 texel coords (u, v) of block k = texture * levels + level, (H, W, 3) uint8.

        centred=True aligns texel centres across levels: level-l texel j averages level-0 texels 2^l j ..
        2^l (j + 1) - 1, so its centre is at level-0 coordinate 2^l (j + 0.5) - 0.5, not 2^l j. Without it each
        level is shifted by (2^l - 1) / 2 level-0 texels (up to ~half a pixel on screen), which moves textures
        as the level of detail changes between frames."""
        scale, s, inv_s = self._scale[k], self._size[k], self._inv_size[k]
        if centred:
            us, vs = (u + 0.5) * scale - 0.5, (v + 0.5) * scale - 0.5
        else:
            us, vs = u * scale, v * scale
        # Wrap into the tile; floor-based because np.mod is several times slower for floats.
        mx = self._x0[k] + (us - np.floor(us * inv_s) * s)
        my = self._y0[k] + (vs - np.floor(vs * inv_s) * s)
        return cv2.remap(self.image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def __post_init__(self) -> None:
        # Flat per-(texture, level) tables: one small gather per pixel instead of 2-D fancy indexing.
        self._x0, self._y0, self._size = self.x0.ravel(), self.y0.ravel(), self.size.ravel()
        self._inv_size = (1.0 / self._size).astype(np.float32)
        self._scale = np.tile(np.exp2(-np.arange(self.levels, dtype=np.float32)), len(self.x0))

    def sample(self, tex: np.ndarray, u: np.ndarray, v: np.ndarray, lod: np.ndarray,
               centred: bool = False) -> np.ndarray:
        """Trilinear texture samples.

        tex: (H, W) int32 texture index; u, v: (H, W) float32 level-0 texel coordinates (wrapped, so any value);
        lod: (H, W) float32 log2 of the pixel footprint in level-0 texels; centred: see _lookup (False keeps the
        original pinhole sequences byte for byte). Returns (H, W, 3) uint8."""
        lod = np.clip(lod, 0.0, self.levels - 1.0)
        lo = np.minimum(lod.astype(np.int32), self.levels - 2)
        frac = (lod - lo).astype(np.float32)
        k = tex * self.levels + lo
        a = self._lookup(k, u, v, centred)
        b = self._lookup(k + 1, u, v, centred)
        return cv2.blendLinear(a, b, 1.0 - frac, frac)
