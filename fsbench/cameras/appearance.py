"""How the rendered objects look: a style per category, colours per instance, painted regions on
the faces of each box (windows, wheels, lights, clothes, stripes).

A surface point is given by its box face (``axis`` 0: the front / back faces, normal along the
box's length; 1: the sides; 2: the top; ``sign`` +1 / -1 which of the two) and its coordinates
``p`` in the box scaled to [-1, 1] (x along the length, heading +x; y along the width; z up).
Each style maps these to a region; the region picks a colour slot of the instance (body,
secondary, tertiary) or a fixed colour (glass, tyre, lights, paint, metal).
"""

from __future__ import annotations

from typing import Final

import numpy as np

from fsbench.typing import FloatArray

CAR, TRUCK, BUS, TRAILER, CONSTRUCTION, CYCLE, PEDESTRIAN, CONE, BARRIER, RACK, OTHER = range(11)

_STYLE_OF: Final[dict[str, int]] = {
    "vehicle.car": CAR, "vehicle.emergency.police": CAR, "vehicle.truck": TRUCK,
    "vehicle.emergency.ambulance": TRUCK, "vehicle.bus.rigid": BUS, "vehicle.bus.bendy": BUS,
    "vehicle.trailer": TRAILER, "vehicle.construction": CONSTRUCTION, "vehicle.bicycle": CYCLE,
    "vehicle.motorcycle": CYCLE, "movable_object.trafficcone": CONE, "movable_object.barrier": BARRIER,
    "static_object.bicycle_rack": RACK,
}

BODY, SECONDARY, TERTIARY, GLASS, TYRE, HEADLIGHT, TAILLIGHT, PAINT, METAL, HAIR = range(10)
FIXED_RGB: Final[np.ndarray] = np.array([
    [0, 0, 0], [0, 0, 0], [0, 0, 0],  # instance slots (taken from the instance)
    [46, 58, 70],  # glass
    [24, 24, 26],  # tyres, bumpers, chassis
    [236, 232, 200],  # head lights
    [190, 24, 20],  # tail lights
    [236, 236, 230],  # white paint
    [150, 152, 158],  # metal
    [40, 30, 24],  # hair
], dtype=np.float32)

# palettes per style: (body, secondary, tertiary), each a list of RGB
_WHITE, _BLACK, _SILVER, _GREY = (232, 232, 228), (28, 28, 30), (168, 170, 174), (104, 106, 110)
_CAR = [_WHITE, _WHITE, _BLACK, _BLACK, _SILVER, _SILVER, _GREY, (150, 28, 26), (34, 58, 128), (24, 34, 66),
        (40, 78, 50), (186, 172, 138), (212, 176, 40)]
_CLOTHES = [(30, 30, 34), (200, 200, 196), (120, 30, 36), (36, 64, 120), (60, 90, 60), (170, 140, 90),
            (190, 90, 40), (90, 60, 110), (140, 140, 146), (210, 180, 60)]
_TROUSERS = [(36, 44, 70), (28, 28, 30), (90, 90, 96), (140, 120, 90), (60, 50, 40)]
_SKIN = [(238, 200, 170), (220, 170, 130), (180, 130, 90), (130, 90, 60), (90, 60, 40)]
_HIVIS = [(228, 214, 40), (240, 130, 30)]
PALETTES: Final[dict[int, tuple[list, list, list]]] = {
    CAR: (_CAR, [_BLACK], [_BLACK]),
    TRUCK: ([_WHITE, (170, 30, 30), (30, 60, 140), (220, 180, 40), (40, 90, 50), _SILVER],
            [_WHITE, _SILVER, _GREY, (120, 90, 60), (200, 200, 190)], [_BLACK]),
    BUS: ([(190, 30, 30), _WHITE, (40, 120, 70), (40, 80, 160), (220, 190, 60)], [_WHITE, (220, 190, 60)],
          [_BLACK]),
    TRAILER: ([_WHITE, _SILVER, _GREY, (180, 160, 130)], [_WHITE, _SILVER, (60, 90, 140)], [_BLACK]),
    CONSTRUCTION: ([(230, 176, 30), (232, 120, 24)], [_GREY], [_BLACK]),
    CYCLE: ([_BLACK, (150, 30, 30), (40, 60, 130), _SILVER, _GREY], _CLOTHES, [(220, 220, 220), _BLACK, (180, 30, 30)]),
    PEDESTRIAN: (_CLOTHES, _TROUSERS, _SKIN),
    CONE: ([(240, 108, 20)], [_WHITE], [_BLACK]),
    BARRIER: ([(196, 40, 30), (232, 118, 28), (220, 200, 40)], [_WHITE], [_GREY]),
    RACK: ([_SILVER], [_GREY], [_GREY]),
    OTHER: ([(110, 90, 70), (90, 92, 96), (60, 110, 60), (140, 110, 80), (40, 40, 44)], [_GREY], [_GREY]),
}


def style_of(category: np.ndarray) -> np.ndarray:
    """Style (N,) int of nuScenes category names (N,): pedestrians by prefix, the rest by name."""
    return np.array([_STYLE_OF.get(c, PEDESTRIAN if c.startswith("human.") else OTHER) for c in category.tolist()],
                    dtype=np.int8)


def instance_colours(rng: np.random.Generator, style: np.ndarray, category: np.ndarray) -> np.ndarray:
    """Colours (N, 3, 3) float32 (body, secondary, tertiary slots; RGB 0-255) of N instances:
    a palette entry per slot, varied by +-6 % per channel."""
    n = len(style)
    out = np.zeros((n, 3, 3), np.float32)
    picks = rng.random((n, 3))
    jitter = np.clip(rng.normal(1.0, 0.06, (n, 3, 3)), 0.8, 1.2).astype(np.float32)
    for s, slots in PALETTES.items():
        rows = np.flatnonzero(style == s)
        for j, palette in enumerate(slots):
            table = np.array(palette, np.float32)
            out[rows, j] = table[(picks[rows, j] * len(table)).astype(np.intp)]
    hivis = np.flatnonzero(category == "human.pedestrian.construction_worker")
    out[hivis, 0] = np.array(_HIVIS, np.float32)[(picks[hivis, 0] * 2).astype(np.intp)]
    out[np.flatnonzero(category == "human.pedestrian.police_officer"), 0] = (28, 36, 70)
    out[np.flatnonzero(np.isin(category, ["vehicle.emergency.police", "vehicle.emergency.ambulance"])), 0] = _WHITE
    return np.clip(out * jitter, 0, 255)


def regions(style: np.ndarray, axis: np.ndarray, sign: np.ndarray, p: FloatArray, rider: np.ndarray) -> np.ndarray:
    """Region (M,) int8 of surface points (module docstring): ``style``, ``axis``, ``sign``
    (M,), ``p`` (M, 3), ``rider`` (M,) whether a cycle carries a rider."""
    out = np.full(len(style), BODY, np.int8)
    for s, paint in _PAINTERS.items():
        idx = np.flatnonzero(style == s)
        if len(idx):
            sub = np.full(len(idx), BODY, np.int8)
            paint(_Surface(sub, axis[idx], sign[idx], p[idx], rider[idx]))
            out[idx] = sub
    return out


class _Surface:
    """The points of one style being painted: ``paint(where, region)`` sets their regions."""

    def __init__(self, out: np.ndarray, axis: np.ndarray, sign: np.ndarray, p: FloatArray, rider: np.ndarray) -> None:
        self.out, self.rider = out, rider
        self.x, self.y, self.z = p[:, 0], p[:, 1], p[:, 2]
        self.ax, self.ay = np.abs(self.x), np.abs(self.y)
        self.side, self.end, self.top = axis == 1, axis == 0, axis == 2
        self.front, self.back = self.end & (sign > 0), self.end & (sign < 0)

    def paint(self, where: np.ndarray, region: int) -> None:
        self.out[where] = region


def _car(f: _Surface) -> None:  # a window band, wheels, lights
    x, z, ax, ay = f.x, f.z, f.ax, f.ay
    f.paint(f.side & (z > 0.22) & (z < 0.78) & (ax < 0.62) & (np.abs(x - 0.05) > 0.04), GLASS)
    f.paint(f.end & (z > 0.22) & (z < 0.78) & (ay < 0.8), GLASS)
    f.paint(f.side & (z < -0.42) & (ax > 0.48) & (ax < 0.8), TYRE)
    f.paint(f.end & (z < -0.78), TYRE)
    f.paint(f.front & (z > -0.38) & (z < -0.08) & (ay > 0.52) & (ay < 0.9), HEADLIGHT)
    f.paint(f.back & (z > -0.3) & (z < 0.0) & (ay > 0.55) & (ay < 0.92), TAILLIGHT)


def _truck(f: _Surface) -> None:  # a cab at the front, a cargo box behind
    x, z, ay = f.x, f.z, f.ay
    f.paint((x < 0.42) & ~f.top, SECONDARY)
    f.paint(f.side & (x > 0.55) & (x < 0.9) & (z > 0.0) & (z < 0.55), GLASS)
    f.paint(f.front & (z > 0.0) & (z < 0.6) & (ay < 0.85), GLASS)
    f.paint(f.side & (z < -0.6) & ((np.abs(x - 0.72) < 0.1) | (np.abs(x + 0.55) < 0.16)), TYRE)
    f.paint(f.front & (z > -0.6) & (z < -0.4) & (ay > 0.6), HEADLIGHT)
    f.paint(f.back & (z > -0.7) & (z < -0.5) & (ay > 0.7), TAILLIGHT)


def _bus(f: _Surface) -> None:  # a long window band with pillars, a big windscreen
    x, z, ax, ay = f.x, f.z, f.ax, f.ay
    f.paint(f.side & (z > 0.02) & (z < 0.62) & (ax < 0.93) & (((x + 1.0) * 6.0) % 1.0 > 0.12), GLASS)
    f.paint(f.side & (z > -0.32) & (z < -0.18), SECONDARY)
    f.paint(f.end & (z > -0.1) & (z < 0.78) & (ay < 0.86), GLASS)
    f.paint(f.side & (z < -0.62) & ((np.abs(x - 0.7) < 0.07) | (np.abs(x + 0.62) < 0.07)), TYRE)
    f.paint(f.front & (z > -0.72) & (z < -0.55) & (ay > 0.6), HEADLIGHT)


def _trailer(f: _Surface) -> None:  # a box on a dark chassis
    f.paint(~f.top, SECONDARY)
    f.paint((f.z < -0.68) & ~f.top, TYRE)


def _construction(f: _Surface) -> None:  # a cab on top, dark tracks
    x, z = f.x, f.z
    f.paint(f.side & (z > 0.2) & (z < 0.85) & (x > 0.1) & (x < 0.7), GLASS)
    f.paint(f.end & (z > 0.2) & (z < 0.85) & (f.ay < 0.7), GLASS)
    f.paint((z < -0.5) & ~f.top, TYRE)


def _cycle(f: _Surface) -> None:  # a dark frame on wheels, a rider in clothes and a helmet
    z, ax = f.z, f.ax
    f.paint((z < -0.1) & (ax > 0.3) & ~f.top, TYRE)
    f.paint(f.rider & (z > 0.0) & (ax < 0.5), SECONDARY)
    f.paint(f.rider & (z > 0.7) & (ax < 0.4), TERTIARY)


def _pedestrian(f: _Surface) -> None:  # hair, face, shirt, trousers
    f.paint(f.z < -0.08, SECONDARY)
    f.paint(f.z > 0.72, TERTIARY)
    f.paint(f.z > 0.92, HAIR)


def _cone(f: _Surface) -> None:  # a white band, a black foot
    f.paint((f.z > 0.05) & (f.z < 0.4), PAINT)
    f.paint(f.z < -0.86, TYRE)


def _barrier(f: _Surface) -> None:  # stripes across the long faces, metal feet
    f.paint(f.end & (((f.y + 1.0) * 3.0).astype(np.int64) % 2 == 1) & (f.z > -0.7), PAINT)
    f.paint(f.z < -0.7, METAL)


def _rack(f: _Surface) -> None:
    f.paint(np.ones(len(f.z), bool), METAL)


def _other(f: _Surface) -> None:  # a dark foot
    f.paint((f.z < -0.8) & ~f.top, TYRE)


_PAINTERS: Final = {CAR: _car, TRUCK: _truck, BUS: _bus, TRAILER: _trailer, CONSTRUCTION: _construction,
                    CYCLE: _cycle, PEDESTRIAN: _pedestrian, CONE: _cone, BARRIER: _barrier, RACK: _rack,
                    OTHER: _other}


def rack_opaque(axis: np.ndarray, p: FloatArray, length_m: FloatArray) -> np.ndarray:
    """Whether surface points (M,) of bicycle racks are on the frame (rails and posts every
    0.75 m; the rest of the box is open): ``axis`` (M,), ``p`` (M, 3), ``length_m`` (M,)."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    posts = (((x + 1.0) * 0.5 * length_m / 0.75) % 1.0) < 0.12
    rails = z > 0.8
    return np.where(axis == 1, rails | posts, np.where(axis == 0, rails | (np.abs(y) > 0.8), np.abs(y) > 0.8))


def surface_rgb(region: np.ndarray, box: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """RGB (M, 3) float32 of regions (M,) on boxes (M,) whose colour slots are ``colours`` (N, 3, 3)."""
    table = np.concatenate([colours, np.broadcast_to(FIXED_RGB[3:], (len(colours),) + FIXED_RGB[3:].shape)], axis=1)
    return table.reshape(-1, 3)[box * len(FIXED_RGB) + region]


__all__ = ["FIXED_RGB", "PALETTES", "instance_colours", "rack_opaque", "regions", "style_of", "surface_rgb"]
