"""Reading a nuScenes map expansion file (``DATAROOT/maps/expansion/<location>.json``, v1.3 and
later) into the arrays a lane graph needs (docs/formats.md, "HD map").

msgspec decodes the file against a typed model of the layers used (``lane``, ``lane_connector``,
``arcline_path_3``, ``connectivity``, ``polygon``, ``node``, ``stop_line``, ``ped_crossing``,
``drivable_area``; the other layers are skipped without being built). Then the references the
graph needs are checked, each refusal a one-line :class:`DataError` naming the file, the layer and the token:

- ``version`` below 1.3 (the devkit refuses such a file too);
- a lane or lane connector whose ``polygon_token`` has no polygon, or without an arcline path;
- an ``arcline_path_3`` key that is no lane or lane connector, a path whose ``shape`` is not one
  of the six Dubins words, a radius that is not finite and > 0, a segment length that is not
  finite and >= 0;
- a stop line, pedestrian crossing or drivable area whose polygon, or one of its nodes, is missing.

``connectivity`` naming a token that has no lane or lane-connector record (known defects of the
real maps, devkit issues #415, #722, #885) is tolerated: that edge is dropped and counted.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import re
from pathlib import Path
from typing import Final

import msgspec
import numpy as np
import orjson

from fsbench.errors import DataError
from fsbench.map.arcline import DUBINS_WORDS, LETTER_SIGN
from fsbench.typing import BoolArray, FloatArray, IntArray

MIN_VERSION: Final[tuple[int, int]] = (1, 3)
TOP_LEVEL_KEYS: Final[tuple[str, ...]] = (
    "version", "canvas_edge", "polygon", "line", "node", "drivable_area", "road_segment", "road_block", "lane",
    "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
    "lane_connector", "arcline_path_3", "connectivity")
"""Every top-level key of a v1.3 file (the devkit's ``_load_layers`` reads all of them)."""


class _Node(msgspec.Struct, gc=False):
    token: str
    x: float
    y: float


class _Hole(msgspec.Struct, gc=False):
    node_tokens: list[str]


class _Polygon(msgspec.Struct, gc=False):
    token: str
    exterior_node_tokens: list[str]
    holes: list[_Hole] = []


class _Lane(msgspec.Struct, gc=False):
    token: str
    polygon_token: str
    lane_type: str | None = None


class _PolygonRecord(msgspec.Struct, gc=False):
    token: str
    polygon_token: str


class _DrivableArea(msgspec.Struct, gc=False):
    token: str
    polygon_tokens: list[str] = []


class _Path(msgspec.Struct, gc=False):
    start_pose: tuple[float, float, float]
    shape: str
    radius: float
    segment_length: tuple[float, float, float]


class _Links(msgspec.Struct, gc=False):
    incoming: list[str] = []
    outgoing: list[str] = []


class _Expansion(msgspec.Struct):
    version: str | float
    canvas_edge: tuple[float, float]
    node: list[_Node]
    polygon: list[_Polygon]
    lane: list[_Lane]
    lane_connector: list[_PolygonRecord]
    arcline_path_3: dict[str, list[_Path]]
    connectivity: dict[str, _Links]
    stop_line: list[_PolygonRecord] = []
    ped_crossing: list[_PolygonRecord] = []
    drivable_area: list[_DrivableArea] = []


_DECODER: Final = msgspec.json.Decoder(_Expansion)
_AT: Final = re.compile(r"\$\.(\w+)(?:\[(\d+)\]|\[['\"]?([^\]'\"]+)['\"]?\])?")


@dataclasses.dataclass(frozen=True)
class Polygons:
    """Polygons of one layer: exterior rings and holes as (V, 2) arrays."""

    tokens: list[str]
    exteriors: list[FloatArray]
    holes: list[list[FloatArray]]


@dataclasses.dataclass(frozen=True)
class MapExpansion:
    """What a lane graph needs of one map expansion file. Lanes are the ``lane`` records in file
    order, then the ``lane_connector`` records."""

    path: Path
    location: str
    version: str
    canvas_edge: tuple[float, float]
    sha256: str
    lane_tokens: list[str]  # (L,)
    is_connector: BoolArray  # (L,)
    lane_type: list[str | None]  # (L,) None for connectors
    path_lane: IntArray  # (P,) the lane of each arcline path (lane order, then path order)
    start_pose: FloatArray  # (P, 3)
    kappa: FloatArray  # (P, 3) segment curvatures sigma_i / radius
    segment_length: FloatArray  # (P, 3)
    links: IntArray  # (E, 2) lane -> outgoing lane (from outgoing and incoming lists, unique, sorted)
    dropped_links: int  # connectivity entries naming a token without a lane or connector record
    stop_lines: Polygons
    ped_crossings: Polygons
    drivable_area: Polygons  # every polygon of every drivable_area record, in file order (the devkit's)

    @property
    def n_lanes(self) -> int:
        return int((~self.is_connector).sum())

    @property
    def n_connectors(self) -> int:
        return int(self.is_connector.sum())


def _version(raw: str | float, path: Path) -> str:
    text = raw if isinstance(raw, str) else repr(raw)
    if not re.fullmatch(r"\d+(\.\d+)*", text):
        raise DataError(f"{path}: field `version` is {text!r}, not a version number like '1.3'")
    parts = tuple(int(p) for p in text.split("."))
    if parts < MIN_VERSION:
        raise DataError(f"{path}: map version {text} is below 1.3 (the nuScenes devkit refuses it too): "
                        "download the map expansion v1.3 or later")
    return text


def _decode_error(path: Path, buf: bytes, exc: Exception) -> DataError:
    """The message naming the layer and the token of the record msgspec refused."""
    msg = str(exc)
    where = ""
    at = msg.rsplit(" - at `", 1)
    if len(at) == 2:
        m = _AT.match(at[1].rstrip("`"))
        if m:
            layer, index, key = m.group(1), m.group(2), m.group(3)
            where = f" layer `{layer}`"
            if key is not None:
                where += f" token {key}"
            elif index is not None:
                try:
                    token = orjson.loads(buf)[layer][int(index)].get("token")
                    where += f" record {index} (token {token})"
                except Exception:  # noqa: BLE001 (the message stays useful without the token)
                    where += f" record {index}"
        msg = at[0]
    if "missing required field" in msg and not where:
        return DataError(f"{path}: not a map expansion file: {msg}")
    return DataError(f"{path}:{where}: {msg}")


def read_expansion(path: Path, location: str | None = None) -> MapExpansion:
    """Read and check ``path`` (module docstring); ``location`` defaults to the file's stem."""
    path = Path(path)
    try:
        buf = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{path}: no such map expansion file") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read it ({exc.strerror})") from None
    if not buf.lstrip().startswith(b"{"):
        raise DataError(f"{path}: not a map expansion file (a JSON object)")
    try:
        version_only = msgspec.json.decode(buf, type=dict[str, msgspec.Raw]).get("version")
    except (msgspec.DecodeError, msgspec.ValidationError, RecursionError) as exc:
        raise DataError(f"{path}: not valid JSON: {exc}") from None
    if version_only is None:
        raise DataError(f"{path}: no `version` (a map before 1.3: the nuScenes devkit refuses it too): "
                        "download the map expansion v1.3 or later")
    _version(msgspec.json.decode(version_only), path)
    try:
        doc = _DECODER.decode(buf)
    except (msgspec.DecodeError, msgspec.ValidationError, RecursionError) as exc:
        raise _decode_error(path, buf, exc) from None
    return _assemble(doc, path, location or path.stem, hashlib.sha256(buf).hexdigest())


def _assemble(doc: _Expansion, path: Path, location: str, sha256: str) -> MapExpansion:
    version = _version(doc.version, path)
    polygons = {p.token: p for p in doc.polygon}
    records = [(r, "lane") for r in doc.lane] + [(r, "lane_connector") for r in doc.lane_connector]
    tokens = [r.token for r, _ in records]
    index = {t: i for i, t in enumerate(tokens)}
    if len(index) != len(tokens):
        dup = next(t for i, t in enumerate(tokens) if index[t] != i)
        raise DataError(f"{path}: layer `lane`/`lane_connector`: token {dup} appears twice")
    for rec, layer in records:
        if rec.polygon_token not in polygons:
            raise DataError(f"{path}: layer `{layer}` token {rec.token}: polygon_token {rec.polygon_token} "
                            "has no record in layer `polygon`")
    for key in doc.arcline_path_3:
        if key not in index:
            raise DataError(f"{path}: layer `arcline_path_3` token {key}: no lane or lane_connector has this token")
    starts, signs, radii, segs, owner = [], [], [], [], []
    for i, (rec, layer) in enumerate(records):
        paths = doc.arcline_path_3.get(rec.token)
        if not paths:
            raise DataError(f"{path}: layer `{layer}` token {rec.token}: no arcline path in layer `arcline_path_3`")
        for j, p in enumerate(paths):
            if p.shape not in DUBINS_WORDS:
                raise DataError(f"{path}: layer `arcline_path_3` token {rec.token} path {j}: unknown segment "
                                f"type {p.shape!r} (expected one of {', '.join(DUBINS_WORDS)})")
            if not (math.isfinite(p.radius) and p.radius > 0):
                raise DataError(f"{path}: layer `arcline_path_3` token {rec.token} path {j}: radius {p.radius} "
                                "is not finite and > 0")
            if not all(math.isfinite(v) and v >= 0 for v in p.segment_length) or not all(
                    math.isfinite(v) for v in p.start_pose):
                raise DataError(f"{path}: layer `arcline_path_3` token {rec.token} path {j}: a segment_length "
                                "that is not finite and >= 0, or a start_pose that is not finite")
            starts.append(p.start_pose)
            signs.append([LETTER_SIGN[c] for c in p.shape])
            radii.append(p.radius)
            segs.append(p.segment_length)
            owner.append(i)
    links, dropped = [], 0
    for key, rec in doc.connectivity.items():
        src = index.get(key)
        for other, outgoing in [(t, True) for t in rec.outgoing] + [(t, False) for t in rec.incoming]:
            dst = index.get(other)
            if src is None or dst is None:
                dropped += 1
            else:
                links.append((src, dst) if outgoing else (dst, src))
    link_arr = np.unique(np.array(links, dtype=np.int64).reshape(-1, 2), axis=0)
    nodes = {n.token: (n.x, n.y) for n in doc.node}
    n_paths = len(owner)
    return MapExpansion(
        path=path, location=location, version=version, canvas_edge=tuple(doc.canvas_edge), sha256=sha256,
        lane_tokens=tokens, is_connector=np.array([layer == "lane_connector" for _, layer in records], dtype=bool),
        lane_type=[rec.lane_type if layer == "lane" else None for rec, layer in records],  # type: ignore[attr-defined]
        path_lane=np.array(owner, dtype=np.int64),
        start_pose=np.array(starts, dtype=np.float64).reshape(n_paths, 3),
        kappa=np.array(signs, dtype=np.float64).reshape(n_paths, 3) / np.array(radii, dtype=np.float64)[:, None],
        segment_length=np.array(segs, dtype=np.float64).reshape(n_paths, 3),
        links=link_arr, dropped_links=dropped,
        stop_lines=_polygons(doc.stop_line, "stop_line", polygons, nodes, path),
        ped_crossings=_polygons(doc.ped_crossing, "ped_crossing", polygons, nodes, path),
        drivable_area=_polygons([_PolygonRecord(r.token, t) for r in doc.drivable_area for t in r.polygon_tokens],
                                "drivable_area", polygons, nodes, path))


def _polygons(records: list[_PolygonRecord], layer: str, polygons: dict[str, _Polygon],
              nodes: dict[str, tuple[float, float]], path: Path) -> Polygons:
    def ring(tokens: list[str], owner: str) -> FloatArray:
        try:
            return np.array([nodes[t] for t in tokens], dtype=np.float64).reshape(-1, 2)
        except KeyError as exc:
            raise DataError(f"{path}: layer `{layer}` token {owner}: node {exc.args[0]} of its polygon has no "
                            "record in layer `node`") from None

    exteriors, holes = [], []
    for rec in records:
        poly = polygons.get(rec.polygon_token)
        if poly is None:
            raise DataError(f"{path}: layer `{layer}` token {rec.token}: polygon_token {rec.polygon_token} has no "
                            "record in layer `polygon`")
        exteriors.append(ring(poly.exterior_node_tokens, rec.token))
        holes.append([ring(h.node_tokens, rec.token) for h in poly.holes])
    return Polygons([r.token for r in records], exteriors, holes)
