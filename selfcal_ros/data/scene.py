"""A procedural street and a vectorised numpy ray caster for it.

Scene (world frame: x right, y down, z forward; ground at y = CAMERA_HEIGHT): a road with sidewalks; on both sides
building facades at three setbacks plus a tall back row, so the view is closed by walls at varied depths; parked
cars, poles and kiosks as boxes; optionally cars driving along the street (`Movers`); a backdrop sphere of radius
BACKDROP_M around the camera so every ray ends at a finite depth. The backdrop (seen only at the street's far end
and above low roofs) is textured by direction, i.e. it moves like a scene at infinity while its depth reads
BACKDROP_M: a warp with the true depth misplaces it by about
|translation| x |pixel - principal point| / BACKDROP_M (1 px at 90 px from the principal point for 1 m), which its
smooth cloud/skyline texture keeps photometrically small. Rays come from the camera model's unprojection
(`pixel_rays`), so another model (fisheye) only has to supply its own rays and box projection.

Per frame: ray-plane hits for ground and facades (with progressive compaction: a pixel settled by a near wall is
not tested against the walls behind it), slab tests for boxes inside their projected bounding rectangles only, then
one trilinear atlas lookup for the whole frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from selfcal_ros.data.motion import CAMERA_HEIGHT
from selfcal_ros.data.texture import TILE, TextureAtlas, facade_texture, paving_texture, panel_texture, \
    road_texture, sky_texture

BACKDROP_M = 90.0                       # range of the far backdrop: the largest depth any pixel can have
SKY_RANGE_M = 1000.0                    # wide (fisheye) cameras: range reported for the backdrop (see render)
CELL_M = 0.5                            # facade look-up resolution along the street
FACADE_X = (9.5, 11.5, 14.0, 18.0)      # lateral distance of the facade setbacks; the last is the back row
ROAD_HALF_WIDTH = 7.0                   # road |x| < 7 m, sidewalk beyond
# Texture ids in the atlas.
T_ROAD, T_PAVING, T_BRICK, T_PLASTER, T_PANEL, T_SKY = range(6)
_TEXEL = (0.02, 0.02, 0.02, 0.025, 0.01, 2 * np.pi / TILE)
# Surface codes per pixel.
S_SKY, S_GROUND, S_BOX = 0, 1, 2
S_FACADE = 3                            # + side * len(FACADE_X) + level
MOVER_LANE_X = 2.9                      # driving lanes beside the camera's: right = with the camera, left = oncoming
MOVER_SPEED = (5.0, 12.0)               # m/s along the street
# Movers wrap within this z range around the camera: they vanish behind it and reappear at the backdrop (static
# boxes beyond BACKDROP_M are hidden the same way), so a sequence of any length keeps its traffic.
MOVER_WINDOW = (-20.0, BACKDROP_M)


_CORNER_SEL = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], bool)     # box corner i: max on axis?
_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pinhole unprojection of every pixel centre: (3, H, W) float32 rays with z = 1 (so ray length t = z-depth).

    The only camera-model-specific piece of the ray caster besides `project_points`."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([u, v, np.ones_like(u)], 0).reshape(3, -1)
    rays = np.linalg.inv(K) @ pix
    return (rays / rays[2:3]).reshape(3, height, width).astype(np.float32)


def project_points(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points X (3, N) with z > 0 -> pixels (2, N)."""
    x = K @ X
    return x[:2] / x[2:3]


def _pixel_angle(rays: np.ndarray) -> np.ndarray:
    """Angular size of each pixel (radians), from neighbouring unit rays: (H, W) float32. Model-agnostic."""
    unit = rays / np.linalg.norm(rays, axis=0, keepdims=True)
    du = np.linalg.norm(np.diff(unit, axis=2, append=2 * unit[:, :, -1:] - unit[:, :, -2:-1]), axis=0)
    dv = np.linalg.norm(np.diff(unit, axis=1, append=2 * unit[:, -1:, :] - unit[:, -2:-1, :]), axis=0)
    return np.maximum(du, dv).astype(np.float32)


@dataclass
class StreetLayout:
    """Everything that does not change with time.

    facade_top: (2 sides, L levels, C cells) float32 world y of each facade's top edge (+inf = no building there);
    facade_id: (2, L, C) int32 building index; buildings: (B, 7) float32 rows [tex, u_off, v_off, r, g, b, shade];
    box_min, box_max: (M, 3) float32 corners; box_attr: (M, 6) float32 rows [tex, u_off, v_off, r, g, b]."""
    z_lo: float
    facade_top: np.ndarray
    facade_id: np.ndarray
    buildings: np.ndarray
    box_min: np.ndarray
    box_max: np.ndarray
    box_attr: np.ndarray
    atlas: TextureAtlas
    light_phase: np.ndarray


@dataclass
class Movers:
    """Cars driving along the street (world z) at constant speed: a rigid-scene violation with exact depth.

    size (N, 3) [width x, height y, length z] metres; lane_x (N,) centre x; s0 (N,) metres ahead of the camera at
    t = 0; speed (N,) m/s along +z (negative = oncoming); attr (N, 6) float32 rows as StreetLayout.box_attr;
    ref_t, ref_z (F,) the camera's z along its trajectory (interpolated linearly), which only the wrap follows."""
    size: np.ndarray
    lane_x: np.ndarray
    s0: np.ndarray
    speed: np.ndarray
    attr: np.ndarray
    ref_t: np.ndarray
    ref_z: np.ndarray

    def __len__(self) -> int:
        return len(self.s0)

    def boxes_at(self, time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(box_min (N, 3), box_max (N, 3)) float32 at time_s."""
        lo, hi = MOVER_WINDOW
        z_cam = float(np.interp(time_s, self.ref_t, self.ref_z))
        z = self.ref_z[0] + self.s0 + self.speed * time_s
        # Whole laps of the window only: between wraps a mover's velocity is exactly `speed`.
        z = z - np.floor((z - z_cam - lo) / (hi - lo)) * (hi - lo)
        w, h, length = self.size.T
        bmin = np.stack([self.lane_x - w / 2, CAMERA_HEIGHT - h, z - length / 2], 1)
        bmax = np.stack([self.lane_x + w / 2, np.full_like(w, CAMERA_HEIGHT), z + length / 2], 1)
        return bmin.astype(np.float32), bmax.astype(np.float32)


def make_movers(seed: int, n: int, ref_t: np.ndarray, ref_z: np.ndarray) -> Movers:
    """n cars (about 4.5 x 1.8 x 1.5 m), alternately in the right lane (driving with the camera) and the left lane
    (oncoming), at 5-12 m/s. The cars of one lane share its speed and are evenly spaced along the wrap window, so
    they never overlap each other."""
    rng = np.random.default_rng([seed, 13])
    lo, hi = MOVER_WINDOW
    lane_speed = rng.uniform(*MOVER_SPEED, 2) * np.array([1.0, -1.0])
    # The first car of each lane is in view at t = 0: the one driving along close, the oncoming one further ahead.
    lane_s = np.array([rng.uniform(8, 35), rng.uniform(20, 70)])
    lane = np.arange(n) % 2
    per_lane = np.array([(lane == k).sum() for k in (0, 1)])
    s0 = lane_s[lane] + (np.arange(n) // 2) * (hi - lo) / per_lane[lane]
    scale = rng.uniform(0.92, 1.05, n)                    # at most 1.58 m tall: below the camera (1.65 m)
    attr = np.column_stack([np.full(n, T_PANEL), rng.uniform(0, TILE, (n, 2)), rng.uniform(0.35, 1.3, (n, 3))])
    return Movers(np.array([1.8, 1.5, 4.5])[None] * scale[:, None], np.where(lane == 0, MOVER_LANE_X, -MOVER_LANE_X),
                  s0, lane_speed[lane], attr.astype(np.float32), np.asarray(ref_t, np.float64),
                  np.asarray(ref_z, np.float64))


def make_atlas(seed: int) -> TextureAtlas:
    """The street's textures for `seed` (about 0.5 s of work)."""
    rng = np.random.default_rng([seed, 10])
    tiles = [road_texture(rng, _TEXEL[T_ROAD]), paving_texture(rng),
             facade_texture(rng, (0.62, 0.36, 0.28), 8, 8, bricks=True),
             facade_texture(rng, (0.8, 0.76, 0.66), 8, 8, bricks=False),
             panel_texture(rng), sky_texture(rng)]
    return TextureAtlas.build(tiles, list(_TEXEL))


def build_layout(seed: int, z_lo: float, z_hi: float, atlas: TextureAtlas) -> StreetLayout:
    """Place buildings and boxes along z in [z_lo, z_hi].

    Each side and object kind draws from its own random stream that walks from z_lo outwards, so a longer street
    with the same seed (and z_lo) starts exactly like a shorter one."""
    def stream(*key: int) -> np.random.Generator:
        return np.random.default_rng([seed, 11, *key])

    n_cells = int(np.ceil((z_hi - z_lo) / CELL_M)) + 1
    n_levels = len(FACADE_X)
    top = np.full((2, n_levels, n_cells), np.inf, np.float32)
    ids = np.zeros((2, n_levels, n_cells), np.int32)
    buildings: list[list[float]] = []

    def add_building(rng: np.random.Generator, side: int, level: int, c0: int, c1: int, height: float) -> None:
        tex = T_BRICK if rng.uniform() < 0.5 else T_PLASTER
        tint = rng.uniform(0.8, 1.2, 3)
        shade = 0.95 if side == 1 else 0.78          # sun from the left: right-hand facades are brighter
        buildings.append([tex, rng.uniform(0, TILE), rng.uniform(0, TILE), *tint, shade])
        top[side, level, c0:c1] = CAMERA_HEIGHT - height
        ids[side, level, c0:c1] = len(buildings) - 1

    for side in (0, 1):
        rng, c = stream(side, 0), 0
        while c < n_cells:                          # front rows: a random setback per building, some gaps
            n = int(rng.uniform(6, 25) / CELL_M)
            if rng.uniform() < 0.9:
                add_building(rng, side, int(rng.integers(0, n_levels - 1)), c, c + n, rng.uniform(6, 22))
            c += n
        rng, c = stream(side, 1), 0
        while c < n_cells:                          # the back row closes every gap: tall and continuous
            n = int(rng.uniform(10, 30) / CELL_M)
            add_building(rng, side, n_levels - 1, c, c + n, rng.uniform(18, 40))
            c += n

    bmin: list[list[float]] = []
    bmax: list[list[float]] = []
    battr: list[list[float]] = []

    def add_box(rng: np.random.Generator, x: float, z: float, w: float, h: float, d: float) -> None:
        bmin.append([x - w / 2, CAMERA_HEIGHT - h, z - d / 2])
        bmax.append([x + w / 2, CAMERA_HEIGHT, z + d / 2])
        battr.append([T_PANEL, rng.uniform(0, TILE), rng.uniform(0, TILE), *rng.uniform(0.35, 1.3, 3)])

    for side, sign in enumerate((-1.0, 1.0)):
        rng = stream(side, 2)
        z = z_lo + rng.uniform(0, 8)
        while z < z_hi:                             # parked cars along the kerb
            if rng.uniform() < 0.75:
                s = rng.uniform(0.9, 1.1)
                add_box(rng, sign * rng.uniform(4.6, 6.0), z, 1.8 * s, 1.5 * s, 4.3 * s)
            z += rng.uniform(6, 14)
        rng = stream(side, 3)
        z = z_lo + rng.uniform(0, 15)
        while z < z_hi:                             # poles: thin, tall, at many depths: strong vertical edges
            add_box(rng, sign * 7.4, z, 0.25, rng.uniform(4, 7), 0.25)
            z += rng.uniform(10, 20)
        rng = stream(side, 4)
        z = z_lo + rng.uniform(0, 25)
        while z < z_hi:                             # kiosks and crates on the sidewalk
            add_box(rng, sign * rng.uniform(7.9, 8.8), z, rng.uniform(0.8, 1.4), rng.uniform(0.8, 2.6),
                    rng.uniform(1, 3))
            z += rng.uniform(12, 30)

    return StreetLayout(z_lo, top, ids, np.asarray(buildings, np.float32), np.asarray(bmin, np.float32).reshape(-1, 3),
                        np.asarray(bmax, np.float32).reshape(-1, 3), np.asarray(battr, np.float32).reshape(-1, 6),
                        atlas, stream(9).uniform(0, 2 * np.pi, 4))


class StreetRenderer:
    """Renders (image, depth) of a StreetLayout for one camera (intrinsics fixed at construction).

    rays: (3, H, W) float32 camera-frame rays from the camera model; depth is z-depth = t * ray_z. movers: cars whose
    boxes follow `render`'s time_s (indexed after the layout's static boxes)."""

    # Lambertian-like constant shade per box face (axis, facing sign): fixed sun, so it never changes over time.
    _BOX_SHADE = np.array([[0.8, 0.95], [1.05, 0.6], [0.88, 0.7]], np.float32)   # [axis][face normal -/+]

    def __init__(self, layout: StreetLayout, K: np.ndarray, width: int, height: int, lod_bias: float = 0.5,
                 rays: np.ndarray | None = None, project: Callable[[np.ndarray], np.ndarray] | None = None,
                 wide: bool = False, movers: Movers | None = None):
        # rays / project: another camera model's unprojection (3, H, W) and projection ((3, N) -> (2, N));
        # default pinhole from K. Bounding rectangles of boxes use `project`, so it must be conservative.
        # wide=True (fisheye): rays are unit vectors that may point sideways or backwards, so depth is the range
        # (t |ray|) rather than z, and boxes are found by a cone test on the rays instead of by projection.
        self.layout, self.K, self.width, self.height = layout, np.asarray(K, np.float64), width, height
        self.rays = pixel_rays(self.K, width, height) if rays is None else np.asarray(rays, np.float32)
        self.project = project or (lambda X: project_points(self.K, X))
        self.wide = bool(wide)
        self.ray_z = (np.linalg.norm(self.rays, axis=0) if self.wide else self.rays[2]).astype(np.float32)
        pix_angle = _pixel_angle(self.rays)
        self.log_pix_angle = np.log2(pix_angle)
        if self.wide:
            self._unit_rays = (self.rays / np.linalg.norm(self.rays, axis=0, keepdims=True)).reshape(3, -1)
        self.lod_bias = lod_bias
        # Per-surface colour x fixed sun shading: [sky, road, paving, buildings..., boxes x 3 axes x 2 facings].
        L = layout
        self.movers = movers if movers is not None and len(movers) else None
        self._box_attr = L.box_attr if self.movers is None else np.concatenate([L.box_attr, self.movers.attr])
        box_rows = (self._box_attr[:, None, None, 3:6] * self._BOX_SHADE[None, :, :, None]).reshape(-1, 3)
        self._tints = np.concatenate([np.array([[1.0] * 3, [1.0] * 3, [1.08] * 3], np.float32),
                                      L.buildings[:, 3:6] * L.buildings[:, 6:7], box_rows]).astype(np.float32)

    def render(self, T_world_cam: np.ndarray, time_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """One frame. Returns (image (H, W, 3) uint8 RGB, depth (H, W) float32 z-depth in metres, all finite)."""
        H, W = self.height, self.width
        R = np.asarray(T_world_cam[:3, :3], np.float32)
        o = np.asarray(T_world_cam[:3, 3], np.float32)
        d = (R @ self.rays.reshape(3, -1)).reshape(3, H, W)
        dx, dy, dz = d[0].ravel(), d[1].ravel(), d[2].ravel()
        ox, oy, oz = (float(c) for c in o)
        dnorm = np.sqrt(dx * dx + dy * dy + dz * dz)

        # Backdrop first (every ray hits it), then anything nearer overwrites.
        t = BACKDROP_M / dnorm
        surf = np.zeros(H * W, np.int16)
        with np.errstate(divide="ignore", invalid="ignore"):
            tg = (CAMERA_HEIGHT - oy) / dy
        ground = (dy > 0) & (tg < t)
        t[ground] = tg[ground]
        surf[ground] = S_GROUND

        self._facades(dx, dy, dz, ox, oy, oz, t, surf)
        box_id = np.full(H * W, -1, np.int32)
        box_axis = np.zeros(H * W, np.int8)
        bmin, bmax = self.boxes_at(time_s)
        self._boxes(d, o, R, t.reshape(H, W), surf.reshape(H, W), box_id.reshape(H, W), box_axis.reshape(H, W),
                    bmin, bmax)

        # z-depth for z = 1 rays (pinhole); the range for wide cameras (ray_z holds |ray| there).
        depth = t * self.ray_z.ravel()
        if self.wide:
            # The backdrop is textured by direction, i.e. it is at infinity: a fisheye sees a lot of it sideways,
            # where a 90 m depth would misplace it by ~0.6 deg per metre of travel, so it reports SKY_RANGE_M.
            depth[surf == S_SKY] = SKY_RANGE_M
        depth = depth.reshape(H, W)
        image = self._shade(dx, dy, dz, dnorm, ox, oy, oz, t, surf, box_id, box_axis, time_s, bmin)
        return image, depth.astype(np.float32)

    def boxes_at(self, time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """All boxes at time_s: (box_min (M, 3), box_max (M, 3)) float32, the layout's then the movers'."""
        L = self.layout
        if self.movers is None:
            return L.box_min, L.box_max
        mmin, mmax = self.movers.boxes_at(time_s)
        return np.concatenate([L.box_min, mmin]), np.concatenate([L.box_max, mmax])

    def _facades(self, dx, dy, dz, ox, oy, oz, t, surf) -> None:
        """Ray hits on the facade planes x = +-FACADE_X[k], nearest setback first; updates t and surf in place."""
        L = self.layout
        n_cells = L.facade_top.shape[2]
        for side, sign in ((0, -1.0), (1, 1.0)):
            idx = np.flatnonzero(dx * sign > 1e-6)
            for level, xk in enumerate(FACADE_X):
                if idx.size == 0:
                    break
                th = (sign * xk - ox) / dx[idx]
                tb = t[idx]
                closer = th < tb
                zc = ((oz + th * dz[idx] - L.z_lo) * (1.0 / CELL_M)).astype(np.int32)
                np.clip(zc, 0, n_cells - 1, out=zc)
                hit = closer & (oy + th * dy[idx] > L.facade_top[side, level][zc])
                hit_idx = idx[hit]
                t[hit_idx] = th[hit]
                surf[hit_idx] = S_FACADE + side * len(FACADE_X) + level
                # Settled pixels (hit here, or something nearer than this plane) skip the planes behind.
                idx = idx[closer & ~hit]

    def _boxes(self, d, o, R, t, surf, box_id, box_axis, bmin, bmax) -> None:
        """Slab tests of each box (corners bmin, bmax (M, 3)) against the rays inside its projected bounding
        rectangle; in-place updates."""
        if len(bmin) == 0:
            return
        H, W = self.height, self.width
        Rt = R.T.astype(np.float64)
        centers = 0.5 * (bmin + bmax)
        cz = (centers - o) @ Rt.T
        if self.wide:
            self._boxes_hit(d, o, t, surf, box_id, box_axis, *self._cone_rects(cz, bmin, bmax), bmin, bmax)
            return
        near = np.flatnonzero((cz[:, 2] > -6.0) & (np.linalg.norm(cz, axis=1) < BACKDROP_M + 5))
        if near.size == 0:
            return
        zn = 0.05
        corners = np.where(_CORNER_SEL[None], bmax[near][:, None], bmin[near][:, None])  # (M, 8, 3)
        Xc = (corners - o) @ Rt.T
        front = Xc[..., 2] > zn
        rects = np.zeros((near.size, 4))
        whole = front.all(axis=1)
        if whole.any():                                  # all corners in front: one projection for all boxes
            uv = self.project(Xc[whole].reshape(-1, 3).T).reshape(2, -1, 8)
            rects[whole] = np.stack([uv[0].min(1), uv[0].max(1), uv[1].min(1), uv[1].max(1)], 1)
        for j in np.flatnonzero(~whole & front.any(axis=1)):
            pts = [Xc[j][front[j]]]                      # clip the box at the near plane
            for a, b in _EDGES:
                za, zb = Xc[j, a, 2], Xc[j, b, 2]
                if (za > zn) != (zb > zn):
                    pts.append((Xc[j, a] + (zn - za) / (zb - za) * (Xc[j, b] - Xc[j, a]))[None])
            uv = self.project(np.concatenate(pts).T)
            rects[j] = [uv[0].min(), uv[0].max(), uv[1].min(), uv[1].max()]
        rects[~front.any(axis=1)] = [1, 0, 1, 0]        # entirely behind the camera: empty
        lim = np.array([W, W, H, H], np.float64)
        r0 = np.clip(np.floor(rects - 1), 0, lim).astype(int)
        r1 = np.clip(np.ceil(rects + 2), 0, lim).astype(int)
        self._boxes_hit(d, o, t, surf, box_id, box_axis, near, r0, r1, bmin, bmax)

    def _cone_rects(self, cz: np.ndarray, bmin: np.ndarray, bmax: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Wide cameras: pixel rectangles of each box's bounding cone (conservative for any camera model).

        cz (M, 3) box centres in the camera frame -> (near (K,) box indices, r0 (K, 4), r1 (K, 4)) as in _boxes."""
        H, W = self.height, self.width
        dist = np.linalg.norm(cz, axis=1)
        near = np.flatnonzero(dist < BACKDROP_M + 5)
        radius = 0.5 * np.linalg.norm(bmax[near] - bmin[near], axis=1)
        dist = dist[near]
        # Half-angle of the cone around the sphere enclosing the box (a hair wider for float32 rounding);
        # a camera inside that sphere may see the box anywhere.
        half = np.arcsin(np.clip(radius / np.maximum(dist, 1e-9), 0, 1)) + 1e-3
        cos_lim = np.where(dist <= radius, -2.0, np.cos(np.minimum(half, np.pi))).astype(np.float32)
        dirs = (cz[near] / np.maximum(dist, 1e-9)[:, None]).astype(np.float32)
        r0 = np.zeros((near.size, 4), int)
        r1 = np.zeros((near.size, 4), int)
        for k in range(0, near.size, 8):                 # chunks: 8 boxes x H x W booleans at a time
            hit = (dirs[k:k + 8] @ self._unit_rays).reshape(-1, H, W) >= cos_lim[k:k + 8, None, None]
            rows, cols = hit.any(axis=2), hit.any(axis=1)
            some = np.flatnonzero(rows.any(axis=1))
            j = k + some
            r0[j, 0] = cols[some].argmax(axis=1)
            r1[j, 1] = W - cols[some, ::-1].argmax(axis=1)
            r0[j, 2] = rows[some].argmax(axis=1)
            r1[j, 3] = H - rows[some, ::-1].argmax(axis=1)
        return near, r0, r1

    def _boxes_hit(self, d, o, t, surf, box_id, box_axis, near: np.ndarray, r0: np.ndarray, r1: np.ndarray,
                   bmin: np.ndarray, bmax: np.ndarray) -> None:
        """Slab tests of boxes near[j] against the rays in the pixel rectangles
        [r0[j, 0], r1[j, 1]) x [r0[j, 2], r1[j, 3]); updates t, surf, box_id, box_axis in place."""
        for j in np.flatnonzero((r1[:, 1] > r0[:, 0]) & (r1[:, 3] > r0[:, 2])):
            m = near[j]
            u0, u1, v0, v1 = r0[j, 0], r1[j, 1], r0[j, 2], r1[j, 3]
            dd = d[:, v0:v1, u0:u1]
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / dd
                ta = (bmin[m][:, None, None] - o[:, None, None]) * inv
                tb = (bmax[m][:, None, None] - o[:, None, None]) * inv
            tmin = np.minimum(ta, tb)
            tn = tmin.max(axis=0)
            tf = np.maximum(ta, tb).min(axis=0)
            tt = t[v0:v1, u0:u1]
            hit = (tn <= tf) & (tn > 0) & (tn < tt)
            if not hit.any():
                continue
            tt[hit] = tn[hit]
            surf[v0:v1, u0:u1][hit] = S_BOX
            box_id[v0:v1, u0:u1][hit] = m
            box_axis[v0:v1, u0:u1][hit] = tmin.argmax(axis=0)[hit]

    def _shade(self, dx, dy, dz, dnorm, ox, oy, oz, t, surf, box_id, box_axis, time_s: float,
               bmin: np.ndarray) -> np.ndarray:
        """Texture coordinates, level of detail and shading per surface, then one trilinear atlas lookup.
        bmin (M, 3): this frame's box corners, which anchor box textures (a mover carries its texture along)."""
        L = self.layout
        H, W = self.height, self.width
        P = H * W
        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        tex = np.full(P, T_SKY, np.int32)
        u = np.zeros(P, np.float32)
        v = np.zeros(P, np.float32)
        cos_inc = np.ones(P, np.float32)          # |cos| of the incidence angle: stretches the footprint
        tint = np.zeros(P, np.int32)              # row of self._tints: colour x shade of the surface hit
        texel = L.atlas.texel

        g = np.flatnonzero(surf == S_GROUND)
        road = np.abs(px[g]) < ROAD_HALF_WIDTH
        tex[g] = np.where(road, T_ROAD, T_PAVING)
        u[g] = px[g] / np.where(road, texel[T_ROAD], texel[T_PAVING])
        v[g] = pz[g] / np.where(road, texel[T_ROAD], texel[T_PAVING])
        cos_inc[g] = dy[g] / dnorm[g]
        tint[g] = np.where(road, 1, 2)

        f = np.flatnonzero(surf >= S_FACADE)
        if f.size:
            code = surf[f] - S_FACADE
            side, level = code // len(FACADE_X), code % len(FACADE_X)
            cell = np.clip(((pz[f] - L.z_lo) / CELL_M).astype(np.int32), 0, L.facade_id.shape[2] - 1)
            bid = L.facade_id[side, level, cell]
            b = L.buildings[bid]
            tex[f] = b[:, 0].astype(np.int32)
            tx = texel[tex[f]]
            u[f] = pz[f] / tx + b[:, 1]
            v[f] = (py[f] - CAMERA_HEIGHT) / tx + b[:, 2]
            cos_inc[f] = np.abs(dx[f]) / dnorm[f]
            tint[f] = 3 + bid

        bx = np.flatnonzero(surf == S_BOX)
        if bx.size:
            m = box_id[bx]
            ax = box_axis[bx].astype(np.int64)
            attr = self._box_attr[m]
            tex[bx] = attr[:, 0].astype(np.int32)
            rel = np.stack([px[bx], py[bx], pz[bx]], 1) - bmin[m]
            # Face coordinates: the two axes other than the face normal.
            a1 = np.where(ax == 0, 2, 0)
            a2 = np.where(ax == 1, 2, 1)
            rows = np.arange(bx.size)
            tx = texel[T_PANEL]
            u[bx] = rel[rows, a1] / tx + attr[:, 1]
            v[bx] = rel[rows, a2] / tx + attr[:, 2]
            dcomp = np.stack([dx[bx], dy[bx], dz[bx]], 1)[rows, ax]
            cos_inc[bx] = np.abs(dcomp) / dnorm[bx]
            facing = (dcomp < 0).astype(np.int64)        # the face normal points against the ray
            tint[bx] = 3 + len(L.buildings) + m * 6 + ax * 2 + facing

        s = np.flatnonzero(surf == S_SKY)
        if s.size:
            az = np.arctan2(dx[s], dz[s])
            el = np.arctan2(-dy[s], np.hypot(dx[s], dz[s]))
            u[s] = az / texel[T_SKY]
            v[s] = (0.5 * np.pi - el) / texel[T_SKY]

        rng_m = t * dnorm                                  # metres along the ray (radians x 1 for the sky)
        rng_m[s] = 1.0
        # Footprint: range x pixel angle, stretched by 1/sqrt(cos) (geometric mean of the two footprint axes).
        lod = (np.log2(rng_m / texel[tex]) + self.log_pix_angle.ravel()
               - 0.5 * np.log2(np.maximum(cos_inc, 1e-4)) + self.lod_bias)
        # Wide cameras get centred mip levels: their level of detail varies strongly across the image and between
        # frames, and the uncentred levels' half-texel shifts biased the principal point by ~0.5 px.
        rgb = L.atlas.sample(tex.reshape(H, W), u.reshape(H, W), v.reshape(H, W), lod.reshape(H, W).astype(np.float32),
                             centred=self.wide)
        ph = L.light_phase
        # Mild lighting drift: +-6 % global gain over ~12 s, +-2 % colour balance.
        gain = 1.0 + 0.06 * np.sin(2 * np.pi * time_s / 12.0 + ph[0])
        balance = 1.0 + 0.02 * np.sin(2 * np.pi * time_s / 17.0 + ph[1:4])
        light = (self._tints * (gain * balance).astype(np.float32))[tint].reshape(H, W, 3)
        # One saturating, rounding pass (cv2) instead of clip + astype.
        return cv2.multiply(rgb, light, dtype=cv2.CV_8U)
