"""Render the camera images of a scene: every annotated box as a shaded, painted cuboid on the
ground of the map, under a sky, with exact occlusion.

Each pixel is one ray through its centre (:mod:`fsbench.cameras.geometry` for the conventions).
For every box in front of the camera, the pixels of its projected bounding rectangle (the box
clipped at :data:`NEAR_M`) cast their rays at it (a slab test in the box's frame); a depth buffer
keeps the nearest hit per pixel, so occlusion is exact for any arrangement of boxes, and the
instance mask is the winning box of each pixel. A box's *unoccluded* pixels are all the pixels
its rays hit, whatever lies in front; its visible fraction over the six cameras is visible over
unoccluded pixels. Pixels no box wins see the ground plane (z = 0 in the global frame,
:mod:`fsbench.cameras.scenery`) or, above the horizon, a skyline and the sky. Colours come from
:mod:`fsbench.cameras.appearance`, shaded by the face's orientation to the sun and faded with
distance into the haze.
"""

from __future__ import annotations

import dataclasses
import functools
import io
from typing import Final

import numpy as np

from fsbench.cameras import appearance
from fsbench.cameras.config import CameraConfig
from fsbench.cameras.geometry import invert_pose
from fsbench.cameras.scenery import GROUND_RGB, OFFROAD, Ground
from fsbench.geometry import quaternion_to_matrix
from fsbench.typing import FloatArray

NEAR_M: Final[float] = 0.05
"""Rays hit nothing nearer than this depth (the near plane boxes are clipped at)."""
NOISE_LEVELS: Final[int] = 31
"""The ground's brightness texture in 31 steps of 0.8 % around 1 (the middle one)."""
HAZE_LEVELS: Final[int] = 64
"""The ground's haze in 64 steps (one palette per step: a colour lookup per ground pixel)."""
FINE_FOOTPRINT_M: Final[float] = 0.3
"""Ground farther than this many metres per pixel is read from the coarse raster (no markings)."""
SKYLINE_BINS: Final[int] = 720
_SIGNS: Final[np.ndarray] = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], np.float64)
_EDGES: Final[np.ndarray] = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)
                                      if np.abs(_SIGNS[i] - _SIGNS[j]).sum() == 2])


@dataclasses.dataclass(frozen=True)
class Boxes:
    """The boxes of one sample (N of them) in the global frame, with their appearance."""

    centre: FloatArray  # (N, 3)
    half: FloatArray  # (N, 3) half extents along the box's x (length), y (width), z (height)
    rotation: FloatArray  # (N, 3, 3) box -> global
    style: np.ndarray  # (N,) int8, appearance.style_of
    colours: np.ndarray  # (N, 3, 3) float32 colour slots
    rider: np.ndarray  # (N,) bool


@dataclasses.dataclass(frozen=True, eq=False)
class Lighting:
    """Sun, sky and haze of a scene."""

    sun: FloatArray  # (3,) unit vector towards the sun (global frame)
    ambient: float
    zenith_rgb: FloatArray  # (3,)
    horizon_rgb: FloatArray  # (3,)
    haze_m: float
    ground_rgb: FloatArray  # (len(GROUND_CLASSES), 3)
    ground_noise: np.ndarray  # (T, T) uint8 brightness steps (0 .. NOISE_LEVELS - 1) tiled over the fine raster
    skyline_sin: FloatArray  # (SKYLINE_BINS,) sine of the skyline's elevation per azimuth bin
    skyline_rgb: FloatArray  # (SKYLINE_BINS, 3) in the haze

    @property
    def ground_light(self) -> np.float32:
        """Brightness of the flat ground: ambient plus the sun's elevation."""
        return np.float32(0.55 + 0.45 * self.sun[2] + 0.3 * self.ambient)

    @functools.cached_property
    def ground_palette(self) -> np.ndarray:
        """Colours (256 HAZE_LEVELS, 3) float32 of the textured ground codes (:func:`textured_ground`,
        code = class * 32 + brightness step) in the sun, faded into the haze: row
        code * HAZE_LEVELS + haze step."""
        steps = 1.0 + 0.12 * (np.arange(32) - NOISE_LEVELS // 2) / (NOISE_LEVELS // 2)
        lit = (self.ground_rgb[:, None, :] * steps[None, :, None]).reshape(-1, 1, 3) * self.ground_light
        fade = (np.arange(HAZE_LEVELS) / (HAZE_LEVELS - 1))[None, :, None]
        return (lit * (1.0 - fade) + self.horizon_rgb * fade).reshape(-1, 3).astype(np.float32)


def textured_ground(ground: Ground, light: Lighting) -> Ground:
    """The ground with texture codes (class * 32 + brightness step) instead of classes: the
    fine raster tiled with the scene's brightness texture, the coarse one plain."""
    fine = ground.fine.classes
    tile = light.ground_noise
    reps = (-(-fine.shape[0] // tile.shape[0]), -(-fine.shape[1] // tile.shape[1]))
    noise = np.tile(tile, reps)[: fine.shape[0], : fine.shape[1]]
    plain = np.uint8(NOISE_LEVELS // 2)
    return Ground(fine=dataclasses.replace(ground.fine, classes=(fine * np.uint8(32) + noise).astype(np.uint8)),
                  coarse=dataclasses.replace(ground.coarse, classes=(ground.coarse.classes * np.uint8(32) + plain)))


@dataclasses.dataclass(frozen=True)
class Image:
    """One rendered image: colours, the winning box of each pixel and the per-box counts."""

    rgb: np.ndarray  # (H, W, 3) uint8
    label: np.ndarray  # (H, W) int32: 1 + the index of the box seen, 0 for none
    unoccluded: np.ndarray  # (N,) int64 pixels whose ray hits the box
    visible: np.ndarray  # (N,) int64 pixels where the box is the nearest hit


def scene_lighting(rng: np.random.Generator) -> Lighting:
    """A random sun (elevation 20-65 deg), sky, haze and skyline for one scene."""
    azimuth, elevation = rng.uniform(-np.pi, np.pi), rng.uniform(np.radians(20), np.radians(65))
    sun = np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
    overcast = rng.uniform(0.0, 1.0)
    zenith = np.array([70, 120, 200]) * (1 - overcast) + np.array([170, 175, 182]) * overcast
    horizon = np.array([200, 212, 225]) * (1 - overcast) + np.array([205, 207, 210]) * overcast
    tint = rng.uniform(0.9, 1.1) * np.clip(rng.normal(1.0, 0.03, 3), 0.9, 1.1)
    # a low-frequency brightness texture of the asphalt and paving (1.6 m cells, bilinear)
    from scipy.ndimage import zoom

    noise = zoom(rng.normal(0.0, 0.05, (16, 16)), 16, order=1, mode="grid-wrap")
    step = 0.12 / (NOISE_LEVELS // 2)
    # a skyline of blocks: buildings 2-12 deg wide, 1-9 deg high, some gaps
    heights, colours, filled = [], [], 0
    while filled < SKYLINE_BINS:
        width = int(rng.integers(4, 25))
        high = 0.0 if rng.random() < 0.15 else rng.uniform(np.radians(1.0), np.radians(9.0))
        heights.append(np.full(width, high))
        colours.append(np.repeat(rng.uniform(80, 170) * np.clip(rng.normal(1.0, 0.06, (1, 3)), 0.85, 1.15), width, 0))
        filled += width
    return Lighting(sun=sun, ambient=float(rng.uniform(0.5, 0.65) + 0.15 * overcast),
                    zenith_rgb=zenith.astype(np.float32), horizon_rgb=horizon.astype(np.float32),
                    haze_m=float(rng.uniform(250.0, 700.0)), ground_rgb=(GROUND_RGB * tint).astype(np.float32),
                    ground_noise=np.clip(np.round(noise / step) + NOISE_LEVELS // 2, 0, NOISE_LEVELS - 1).astype(np.uint8),
                    skyline_sin=np.sin(np.concatenate(heights)[:SKYLINE_BINS]),
                    skyline_rgb=(np.concatenate(colours)[:SKYLINE_BINS] * 0.6 + horizon * 0.4).astype(np.float32))


def pixel_rays(intrinsic: FloatArray, width: int, height: int) -> FloatArray:
    """Rays (H W, 3) through the pixel centres in the optical frame, depth component 1, rows
    first (pixel (i, j) at index j W + i)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
    rays = pix @ np.linalg.inv(np.asarray(intrinsic, np.float64)).T
    return rays / rays[:, 2:3]


@dataclasses.dataclass(frozen=True)
class CameraModel:
    """One camera of the rig under a scene's lighting, with what does not change while the ego
    stands level on the ground plane: where each pixel's ray meets the ground (ego frame), how
    hazy the ground is there, and the sky behind the rays that go up."""

    intrinsic: FloatArray  # (3, 3)
    width: int
    height: int
    camera2ego: FloatArray  # (4, 4)
    rays: FloatArray  # (3, H W) optical frame, depth 1 (components first)
    ray_length: FloatArray  # (H W,)
    ground_pix: slice | np.ndarray  # the D pixels whose ray meets the ground (a slice: the rows below the horizon)
    ground_ego: FloatArray  # (2, D) the point met, ego frame
    ground_fine: np.ndarray  # (D,) bool: its footprint allows the fine raster
    ground_haze: np.ndarray  # (D,) intp: the haze step (Lighting.ground_palette)
    sky_pix: slice | np.ndarray  # the U other pixels
    sky_sin: np.ndarray  # (U,) sine of the ray's elevation
    sky_azimuth: np.ndarray  # (U,) azimuth of the ray in the ego frame, from -pi
    sky_rgb: np.ndarray  # (U, 3) float32 sky without the skyline
    sky_index: np.ndarray  # (U,) the sky pixels' indices
    skyline_band: np.ndarray  # indices into the U sky pixels below the skyline's highest point


def camera_model(intrinsic: FloatArray, width: int, height: int, camera2ego: FloatArray,
                 light: Lighting) -> CameraModel:
    """The :class:`CameraModel` of a camera mounted by ``camera2ego`` (4, 4) on a level ego."""
    intrinsic, camera2ego = np.asarray(intrinsic, np.float64), np.asarray(camera2ego, np.float64)
    rays, length, ground_pix, sky_pix, ground_ego, dist, sin_elev, azimuth = _camera_rays(
        intrinsic.tobytes(), width, height, camera2ego.tobytes())
    mix = np.clip(sin_elev * 2.5, 0.0, 1.0).astype(np.float32)[:, None]
    fade = (1.0 - np.exp(-dist / light.haze_m)).astype(np.float32)
    return CameraModel(
        intrinsic=intrinsic, width=width, height=height, camera2ego=camera2ego, rays=rays, ray_length=length,
        ground_pix=ground_pix, ground_ego=ground_ego, ground_fine=dist < FINE_FOOTPRINT_M * float(intrinsic[0, 0]),
        ground_haze=np.round(fade * (HAZE_LEVELS - 1)).astype(np.intp),
        sky_pix=sky_pix, sky_sin=sin_elev, sky_azimuth=azimuth, sky_rgb=light.horizon_rgb * (1.0 - mix) + light.zenith_rgb * mix,
        sky_index=np.arange(width * height)[sky_pix], skyline_band=np.flatnonzero(sin_elev < light.skyline_sin.max()))


@functools.lru_cache(maxsize=12)
def _camera_rays(intrinsic: bytes, width: int, height: int, camera2ego: bytes) -> tuple:
    """The geometry of :class:`CameraModel` (cached per process: every scene has the same rig)."""
    pose = np.frombuffer(camera2ego).reshape(4, 4)
    rays = pixel_rays(np.frombuffer(intrinsic).reshape(3, 3), width, height)
    ego = rays @ pose[:3, :3].T
    length = np.linalg.norm(ego, axis=1)
    down = ego[:, 2] < -1e-9 * length
    ground_pix, sky_pix = np.flatnonzero(down), np.flatnonzero(~down)
    t = -pose[2, 3] / ego[ground_pix, 2]
    ground_ego = (pose[None, :2, 3] + t[:, None] * ego[down, :2]).T.astype(np.float32)
    sin_elev = ego[sky_pix, 2] / length[sky_pix]
    azimuth = np.arctan2(ego[sky_pix, 1], ego[sky_pix, 0]) + np.pi
    if len(ground_pix) and np.array_equal(ground_pix, np.arange(ground_pix[0], len(down))):
        ground_pix, sky_pix = slice(int(ground_pix[0]), None), slice(0, int(ground_pix[0]))  # a level camera
    out = (np.ascontiguousarray(rays.T), length, ground_pix, sky_pix, ground_ego, t * length[down], sin_elev, azimuth)
    for a in out:
        if isinstance(a, np.ndarray):
            a.flags.writeable = False
    return out


def _candidates(rot: FloatArray, centre: FloatArray, half: FloatArray, intrinsic: FloatArray,
                width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Box (P,) and pixel (P,) of every pixel whose centre may see a box: the pixels of the
    rectangle around the box's projection, the box clipped at the near plane. ``rot`` (N, 3, 3)
    box -> camera, ``centre`` (N, 3), ``half`` (N, 3) in the camera frame."""
    corners = centre[:, None, :] + np.einsum("nij,nkj->nki", rot, _SIGNS[None] * half[:, None, :])  # (N, 8, 3)
    z = corners[..., 2]
    a, b = corners[:, _EDGES[:, 0]], corners[:, _EDGES[:, 1]]  # (N, 12, 3)
    za, zb = a[..., 2], b[..., 2]
    crossing = (za > NEAR_M) != (zb > NEAR_M)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(crossing, (NEAR_M - za) / (zb - za), 0.0)
    clipped = a + s[..., None] * (b - a)
    points = np.concatenate([corners, clipped], axis=1)  # (N, 20, 3)
    valid = np.concatenate([z > NEAR_M, crossing], axis=1)
    homo = points @ np.asarray(intrinsic).T
    depth = np.where(valid, homo[..., 2], 1.0)
    uv = homo[..., :2] / depth[..., None]
    lo = np.where(valid[..., None], uv, np.inf).min(axis=1)
    hi = np.where(valid[..., None], uv, -np.inf).max(axis=1)
    size = np.array([width, height])
    first = np.floor(np.clip(lo, -2.0, size + 2.0) - 0.5).clip(0, size).astype(np.int64)
    last = (np.floor(np.clip(hi, -2.0, size + 2.0) - 0.5) + 2).clip(0, size).astype(np.int64)
    span = np.where(valid.any(axis=1)[:, None], last - first, 0)
    count = span[:, 0] * span[:, 1]
    box = np.repeat(np.arange(len(count)), count)
    local = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    cols = first[box, 0] + local % span[box, 0]
    rows = first[box, 1] + local // span[box, 0]
    return box, rows * width + cols


def render_image(camera: CameraModel, ego2global: FloatArray, boxes: Boxes, ground: Ground, light: Lighting) -> Image:
    """Render ``camera`` on the ego at ``ego2global`` (4, 4), which must stand level on the
    ground (:func:`check_level`); ``ground`` from :func:`textured_ground`."""
    n, width, height = len(boxes.centre), camera.width, camera.height
    world2cam = invert_pose(ego2global @ camera.camera2ego)
    rot = world2cam[:3, :3] @ boxes.rotation  # (N, 3, 3) box -> camera
    centre = boxes.centre @ world2cam[:3, :3].T + world2cam[:3, 3]
    idx = np.flatnonzero(centre[:, 2] + np.linalg.norm(boxes.half, axis=1) > NEAR_M)
    box, pix = _candidates(rot[idx], centre[idx], boxes.half[idx], camera.intrinsic, width, height)
    box = idx[box]
    # the slab test in each box's frame, one component at a time: direction d = R^T r,
    # origin o = -R^T c, entry t_in = max_i min(t1_i, t2_i), exit t_out = min_i max(t1_i, t2_i)
    r = [camera.rays[j][pix] for j in range(3)]
    rot_t = rot.reshape(n, 9).T  # rot_t[3 j + i] = R[:, j, i]
    origin = -np.einsum("nji,nj->in", rot, centre)  # (3, N)
    half = boxes.half.T
    t_in = np.full(len(box), -np.inf)
    t_out = np.full(len(box), np.inf)
    lows, ds = [], []
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for i in range(3):
            d = r[0] * rot_t[i][box] + r[1] * rot_t[3 + i][box] + r[2] * rot_t[6 + i][box]
            inv = 1.0 / d
            o, h = origin[i][box], half[i][box]
            t1, t2 = (-h - o) * inv, (h - o) * inv
            low = np.minimum(t1, t2)
            np.maximum(t_in, low, out=t_in)
            np.minimum(t_out, np.maximum(t1, t2), out=t_out)
            lows.append(low)
            ds.append(d)
        hit = np.flatnonzero((t_in <= t_out) & (t_in > NEAR_M))
    box, pix, t_in = box[hit], pix[hit], t_in[hit]
    low = [v[hit] for v in lows]
    d = [v[hit] for v in ds]
    axis = np.where((low[0] >= low[1]) & (low[0] >= low[2]), 0, np.where(low[1] >= low[2], 1, 2))
    d_axis = np.where(axis == 0, d[0], np.where(axis == 1, d[1], d[2]))
    sign = np.where(d_axis > 0, -1, 1).astype(np.int8)

    def surface(rows: np.ndarray) -> FloatArray:  # the hit points (M, 3) in the box, scaled to [-1, 1]
        b = box[rows]
        return np.stack([np.clip((origin[i][b] + t_in[rows] * d[i][rows]) / half[i][b], -1.0, 1.0)
                         for i in range(3)], 1)

    rack = np.flatnonzero(boxes.style[box] == appearance.RACK)
    if len(rack):  # racks are a frame of rails and posts: rays through the gaps pass
        keep = np.ones(len(box), bool)
        keep[rack] = appearance.rack_opaque(axis[rack], surface(rack), 2.0 * half[0][box[rack]])
        box, pix, t_in, axis, sign = box[keep], pix[keep], t_in[keep], axis[keep], sign[keep]
        d = [v[keep] for v in d]
    unoccluded = np.bincount(box, minlength=n)
    depth = np.full(width * height, np.inf)
    np.minimum.at(depth, pix, t_in)
    win = np.flatnonzero(t_in <= depth[pix])
    owner = np.empty(width * height, np.int64)
    owner[pix[win]] = win  # one winner per pixel where two boxes meet at the same depth
    win = win[owner[pix[win]] == win]
    label = np.zeros(width * height, np.int32)
    wb, wp = box[win], pix[win]
    label[wp] = wb + 1
    visible = np.bincount(wb, minlength=n)
    rgb = _background(camera, ego2global, ground, light)
    wa, ws = axis[win], sign[win]
    region = appearance.regions(boxes.style[wb], wa, ws, surface(win), boxes.rider[wb])
    colour = appearance.surface_rgb(region, wb, boxes.colours)
    # Lambert shading by the face's normal (a box axis in the global frame, signed)
    facing = (np.einsum("nji,j->ni", boxes.rotation, light.sun).ravel()[wb * 3 + wa] * ws).astype(np.float32)
    shade = light.ambient + (1.05 - light.ambient) * np.clip(facing, 0.0, 1.0)
    fade = (1.0 - np.exp(-t_in[win] * camera.ray_length[wp] / light.haze_m)).astype(np.float32)
    rgb[wp] = colour * (shade * (1.0 - fade))[:, None] + light.horizon_rgb * fade[:, None]
    image = np.clip(rgb, 0, 255).astype(np.uint8).reshape(height, width, 3)
    return Image(rgb=image, label=label.reshape(height, width), unoccluded=unoccluded, visible=visible)


def _background(camera: CameraModel, ego2global: FloatArray, ground: Ground, light: Lighting) -> np.ndarray:
    """Colours (H W, 3) float32 of the ground, the skyline and the sky, as if no box were there."""
    out = np.empty((camera.width * camera.height, 3), np.float32)
    (c, s), (x, y) = ego2global[:2, 0].astype(np.float32), ego2global[:2, 3]
    gx, gy = camera.ground_ego
    # float32 relative to the fine raster's corner: its cells are 10 cm
    x0, y0 = ground.fine.origin_xy
    dx, dy = np.float32(x - x0), np.float32(y - y0)
    gx, gy = dx + (c * gx - s * gy), dy + (s * gx + c * gy)
    cells, inside = ground.fine.flat_cells(gx, gy, relative=True)
    code = ground.fine.classes.ravel()[cells]
    coarse = np.flatnonzero(~(inside & camera.ground_fine))
    code[coarse] = ground.coarse.lookup(gx[coarse] + np.float32(x0), gy[coarse] + np.float32(y0),
                                        outside=32 * OFFROAD + NOISE_LEVELS // 2)
    out[camera.ground_pix] = light.ground_palette[code.astype(np.intp) * HAZE_LEVELS + camera.ground_haze]
    out[camera.sky_pix] = camera.sky_rgb
    band = camera.skyline_band  # the sky pixels low enough to meet the skyline
    bins = ((camera.sky_azimuth[band] + float(np.arctan2(s, c))) * (SKYLINE_BINS / (2 * np.pi))).astype(np.intp)
    bins %= SKYLINE_BINS
    building = np.flatnonzero(camera.sky_sin[band] < light.skyline_sin[bins])
    out[camera.sky_index[band[building]]] = light.skyline_rgb[bins[building]]
    return out


@dataclasses.dataclass(frozen=True)
class SceneViews:
    """Everything the cameras of one scene see: S samples, C cameras, N annotation boxes in
    the global frame (rows of ``sample_annotation`` of the scene, in file order)."""

    channels: tuple[str, ...]
    width: int
    height: int
    intrinsic: FloatArray  # (C, 3, 3) at the image size
    camera2ego: FloatArray  # (C, 4, 4)
    ego2global: FloatArray  # (S, C, 4, 4) the ego pose at each image's timestamp
    image_files: list[list[str]]  # (S, C) paths relative to DATAROOT
    box_sample: np.ndarray  # (N,) sample index
    box_centre: FloatArray  # (N, 3)
    box_size: FloatArray  # (N, 3) (w, l, h)
    box_rotation: FloatArray  # (N, 4) (w, x, y, z)
    box_category: np.ndarray  # (N,) category names
    box_instance: np.ndarray  # (N,) instance ids (any integers)
    box_rider: np.ndarray  # (N,) bool: a cycle with a rider


@dataclasses.dataclass(frozen=True)
class RenderedScene:
    """What :func:`render_scene` makes: encoded files and per-box pixel counts (all cameras)."""

    files: list[tuple[str, bytes]]  # (path relative to DATAROOT, bytes): images, then masks
    unoccluded: np.ndarray  # (N,) int64
    visible: np.ndarray  # (N,) int64

    @property
    def visible_fraction(self) -> np.ndarray:
        """Visible over unoccluded pixels (N,), 0 for a box no camera sees."""
        return np.where(self.unoccluded > 0, self.visible / np.maximum(self.unoccluded, 1), 0.0)


def mask_file(image_file: str) -> str:
    """The instance mask of an image: ``samples/CAM_X/NAME.jpg`` -> ``masks/CAM_X/NAME.png``."""
    parts = image_file.split("/")
    if len(parts) != 3 or parts[0] != "samples":
        raise ValueError(f"not a key-frame image path samples/<channel>/<file>: {image_file!r}")
    stem = parts[2].rsplit(".", 1)[0]
    return f"masks/{parts[1]}/{stem}.png"


def check_level(ego2global: FloatArray) -> None:
    """ValueError unless every ego pose (..., 4, 4) is a rotation about z at height 0 (the
    renderer's ground is the plane z = 0 under a level car)."""
    rot, z = ego2global[..., :3, :3], ego2global[..., 2, 3]
    tilt = np.abs(rot[..., 2, :2]).max(initial=0.0) + np.abs(rot[..., :2, 2]).max(initial=0.0)
    if tilt > 1e-6 or np.abs(z).max(initial=0.0) > 1e-6:
        raise ValueError("the renderer draws a level ego on the ground plane z = 0; "
                         f"got an ego pose tilted by {tilt:.2g} or at height {np.abs(z).max():.2g} m")


def render_scene(views: SceneViews, ground: Ground, rng: np.random.Generator, config: CameraConfig) -> RenderedScene:
    """Render every image of ``views``, JPEG-encode it (and its mask, 16-bit PNG, value k + 1
    for the sample's k-th box, with ``config.masks``)."""
    from PIL import Image as PILImage

    light = scene_lighting(rng)
    ground = textured_ground(ground, light)
    instances, inverse = np.unique(views.box_instance, return_inverse=True)
    style = appearance.style_of(views.box_category)
    first = np.unique(inverse, return_index=True)[1]
    colours = appearance.instance_colours(rng, style[first], views.box_category[first])[inverse]
    rotation = quaternion_to_matrix(views.box_rotation)
    half = views.box_size[:, [1, 0, 2]] * 0.5
    check_level(views.ego2global)
    cameras = [camera_model(k, views.width, views.height, pose, light)
               for k, pose in zip(views.intrinsic, views.camera2ego)]
    unoccluded = np.zeros(len(views.box_sample), np.int64)
    visible = np.zeros(len(views.box_sample), np.int64)
    images, masks = [], []
    for s in range(len(views.image_files)):
        rows = np.flatnonzero(views.box_sample == s)  # the sample's boxes in file order: mask value k + 1
        if len(rows) >= 2**16:
            raise ValueError(f"sample {s} has {len(rows)} boxes; 16-bit masks hold at most 65535")
        boxes = Boxes(centre=views.box_centre[rows], half=half[rows], rotation=rotation[rows], style=style[rows],
                      colours=colours[rows], rider=views.box_rider[rows])
        for c in range(len(views.channels)):
            img = render_image(cameras[c], views.ego2global[s, c], boxes, ground, light)
            unoccluded[rows] += img.unoccluded
            visible[rows] += img.visible
            buf = io.BytesIO()
            PILImage.fromarray(img.rgb).save(buf, format="JPEG", quality=config.jpeg_quality)
            images.append((views.image_files[s][c], buf.getvalue()))
            if config.masks:
                buf = io.BytesIO()
                PILImage.fromarray(img.label.astype(np.uint16)).save(buf, format="PNG")
                masks.append((mask_file(views.image_files[s][c]), buf.getvalue()))
    return RenderedScene(files=images + masks, unoccluded=unoccluded, visible=visible)


__all__ = ["Boxes", "Image", "Lighting", "RenderedScene", "SceneViews", "mask_file", "pixel_rays", "render_image",
           "render_scene", "scene_lighting"]
