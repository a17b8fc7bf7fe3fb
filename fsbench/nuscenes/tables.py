"""Read the JSON tables of a nuScenes dataroot/version into columnar pandas tables.

Every table is parsed once (orjson) into one column per field; vector fields become one float64
column per component (see :mod:`fsbench.nuscenes.schema`). Joins between tables go through
:meth:`NuScenesTables.lookup`, a vectorised token -> row index map that raises a
:class:`~fsbench.errors.DataError` naming the table, the record and the field when a token points
at nothing.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pandas as pd

from fsbench.errors import DataError
from fsbench.nuscenes.categories import CATEGORY_TO_DETECTION_CLASS
from fsbench.nuscenes.schema import SCHEMAS, TABLE_NAMES, VECTOR_COMPONENTS, TableSchema
from fsbench.typing import IntArray

log = logging.getLogger(__name__)


def _record_label(records: list[Any], i: int) -> str:
    rec = records[i]
    token = rec.get("token") if isinstance(rec, dict) else None
    return f"record {i}" + (f" (token {token})" if isinstance(token, str) else "")


def _missing_field(path: Path, records: list[Any], field: str) -> DataError:
    for i, rec in enumerate(records):
        if not isinstance(rec, dict):
            return DataError(f"{path}: {_record_label(records, i)} is a {type(rec).__name__}, not an object")
        if field not in rec:
            return DataError(f"{path}: {_record_label(records, i)} has no field '{field}'")
    return DataError(f"{path}: cannot read field '{field}'")  # pragma: no cover - defensive


def _bad_vector(path: Path, records: list[Any], field: str, size: int) -> DataError:
    for i, rec in enumerate(records):
        value = rec[field]
        ok = isinstance(value, list) and len(value) == size
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        if not ok:
            return DataError(
                f"{path}: {_record_label(records, i)} field '{field}' must be a list of {size} "
                f"numbers, found {value!r}"
            )
    return DataError(f"{path}: cannot read field '{field}'")  # pragma: no cover - defensive


def parse_table(path: Path, schema: TableSchema, data: bytes) -> pd.DataFrame:
    """Parse the bytes of one nuScenes JSON table into a columnar DataFrame.

    Raises DataError for invalid or truncated JSON, a record without a field of ``schema``, or a
    vector field of the wrong length.
    """
    try:
        records = orjson.loads(data)
    except orjson.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON (truncated or corrupt file?): {exc}") from None
    if not isinstance(records, list):
        raise DataError(f"{path}: expected a JSON array of records, found a {type(records).__name__}")
    columns: dict[str, Any] = {}
    for field in schema.scalars + schema.lists:
        try:
            columns[field] = [r[field] for r in records]
        except (KeyError, TypeError):
            raise _missing_field(path, records, field) from None
    for field in schema.vectors:
        comps = VECTOR_COMPONENTS[field]
        try:
            arr = np.asarray([r[field] for r in records], dtype=np.float64)
        except (KeyError, TypeError):
            raise _missing_field(path, records, field) from None
        except ValueError:
            raise _bad_vector(path, records, field, len(comps)) from None
        if len(records) == 0:
            arr = arr.reshape(0, len(comps))
        if arr.ndim != 2 or arr.shape[1] != len(comps):
            raise _bad_vector(path, records, field, len(comps))
        for j, comp in enumerate(comps):
            columns[f"{field}_{comp}"] = arr[:, j]
    df = pd.DataFrame(columns, columns=list(schema.columns()))
    for field in ("timestamp", "nbr_annotations", "nbr_samples", "num_lidar_pts", "num_radar_pts"):
        if field in df.columns:
            try:
                df[field] = df[field].astype(np.int64)
            except (TypeError, ValueError):
                raise DataError(f"{path}: field '{field}' must be an integer in every record") from None
    return df


def available_versions(dataroot: Path) -> list[str]:
    """Sub-folders of ``dataroot`` that look like a nuScenes version (they hold scene.json)."""
    if not dataroot.is_dir():
        return []
    return sorted(p.name for p in dataroot.iterdir() if (p / "scene.json").is_file())


class NuScenesTables:
    """The tables of one nuScenes dataroot/version, read lazily and cached.

    >>> tables = NuScenesTables(Path("data/nuscenes"), "v1.0-mini")   # doctest: +SKIP
    >>> tables.annotations().head()                                     # doctest: +SKIP
    """

    def __init__(self, dataroot: Path, version: str) -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        if not self.dataroot.is_dir():
            raise DataError(f"dataroot {self.dataroot} does not exist or is not a directory")
        self.table_root = self.dataroot / version
        if not self.table_root.is_dir():
            found = available_versions(self.dataroot)
            hint = f"found: {', '.join(found)}" if found else "it holds no nuScenes version folder"
            raise DataError(
                f"version folder {self.table_root} does not exist ({hint}); "
                f"pass --version with one of the folders present"
            )
        self._tables: dict[str, pd.DataFrame] = {}
        self._checksums: dict[str, str] = {}
        self._indexes: dict[str, pd.Index] = {}

    # ------------------------------------------------------------------ raw tables
    def path(self, name: str) -> Path:
        return self.table_root / f"{name}.json"

    def table(self, name: str) -> pd.DataFrame:
        """The columnar table ``name`` (one of :data:`~fsbench.nuscenes.schema.TABLE_NAMES`)."""
        if name not in SCHEMAS:
            raise KeyError(f"unknown nuScenes table {name!r}; known: {', '.join(TABLE_NAMES)}")
        if name not in self._tables:
            path = self.path(name)
            if not path.is_file():
                raise DataError(f"{path}: table '{name}' is missing from {self.table_root}")
            data = path.read_bytes()
            self._checksums[name] = hashlib.sha256(data).hexdigest()
            self._tables[name] = parse_table(path, SCHEMAS[name], data)
            log.debug("read %s: %d records", path, len(self._tables[name]))
        return self._tables[name]

    @property
    def checksums(self) -> dict[str, str]:
        """sha256 of every table read so far, by table name."""
        return dict(sorted(self._checksums.items()))

    def index(self, name: str) -> pd.Index:
        """Token index of table ``name``; raises DataError on duplicate tokens."""
        if name not in self._indexes:
            idx = pd.Index(self.table(name)["token"])
            if not idx.is_unique:
                dup = idx[idx.duplicated()][0]
                raise DataError(f"{self.path(name)}: token {dup} appears in more than one record")
            self._indexes[name] = idx
        return self._indexes[name]

    def lookup(self, source: str, field: str, target: str, *, optional: bool = False,
               values: Sequence[str] | None = None) -> IntArray:
        """Row index in ``target`` of every token in column ``field`` of table ``source``.

        ``values`` (one per record of ``source``) replaces the column, e.g. the first token of a
        list field. Empty strings map to -1 when ``optional``; any other token that matches no
        record raises DataError naming the source file, the record and the field.
        """
        col = self.table(source)[field] if values is None else pd.Series(values, dtype=object)
        pos = self.index(target).get_indexer(col)
        bad = pos < 0
        if optional:
            bad &= (col != "").to_numpy()
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataError(
                f"{self.path(source)}: record {i} (token {self.table(source)['token'].iloc[i]}) "
                f"field '{field}' = {col.iloc[i]!r} matches no record of {self.path(target).name}"
            )
        return pos.astype(np.int64)

    def check_list_references(self, source: str, field: str, target: str,
                              lists: Sequence[Sequence[str]] | None = None) -> None:
        """Check every token of the list field ``field`` of ``source`` against ``target``."""
        lists = self.table(source)[field].tolist() if lists is None else lists
        flat = [t for tokens in lists for t in tokens]
        owner = np.repeat(np.arange(len(lists)), [len(t) for t in lists])
        pos = self.index(target).get_indexer(pd.Series(flat, dtype=object))
        if (pos < 0).any():
            j = int(np.flatnonzero(pos < 0)[0])
            i = int(owner[j])
            raise DataError(
                f"{self.path(source)}: record {i} (token {self.table(source)['token'].iloc[i]}) "
                f"field '{field}' holds {flat[j]!r}, which matches no record of "
                f"{self.path(target).name}"
            )

    def check_references(self, name: str) -> None:
        """Check every token reference of table ``name`` (``fsbench check``)."""
        for ref in SCHEMAS[name].references:
            if ref.many:
                self.check_list_references(name, ref.field, ref.table)
            else:
                self.lookup(name, ref.field, ref.table, optional=ref.optional)

    # ------------------------------------------------------------------ joined views
    def scenes(self) -> pd.DataFrame:
        """scene table with the log's ``location`` and ``vehicle``."""
        scene = self.table("scene")
        logs = self.table("log")
        pos = self.lookup("scene", "log_token", "log")
        out = scene.copy()
        out["location"] = logs["location"].to_numpy()[pos]
        out["vehicle"] = logs["vehicle"].to_numpy()[pos]
        return out

    def samples(self) -> pd.DataFrame:
        """sample table with scene name and the sample's index within its scene (time order)."""
        sample = self.table("sample")
        scene = self.table("scene")
        pos = self.lookup("sample", "scene_token", "scene")
        out = sample.copy()
        out["scene_name"] = scene["name"].to_numpy()[pos]
        out["index_in_scene"] = (
            out.groupby("scene_token", sort=False)["timestamp"].rank(method="first").astype(np.int64) - 1
        )
        return out

    def annotations(self) -> pd.DataFrame:
        """sample_annotation joined with category, detection class, attribute, visibility, sample
        timestamp and scene.

        Added columns: ``category_name``, ``detection_class`` (None where not evaluated),
        ``num_attributes``, ``attribute_name`` ('' where none; the first where several),
        ``visibility_level``, ``timestamp`` (the sample's), ``scene_token``.
        """
        ann = self.table("sample_annotation")
        out = ann.copy()
        inst_pos = self.lookup("sample_annotation", "instance_token", "instance")
        cat_pos = self.lookup("instance", "category_token", "category")
        cat_names = self.table("category")["name"].to_numpy()
        out["category_name"] = cat_names[cat_pos[inst_pos]]
        out["detection_class"] = out["category_name"].map(CATEGORY_TO_DETECTION_CLASS)
        attr_lists = ann["attribute_tokens"].tolist()
        first = [t[0] if t else "" for t in attr_lists]
        out["num_attributes"] = np.fromiter((len(t) for t in attr_lists), np.int64, len(attr_lists))
        self.check_list_references("sample_annotation", "attribute_tokens", "attribute", attr_lists)
        attr_pos = self.lookup("sample_annotation", "attribute_tokens", "attribute", optional=True,
                               values=first)
        attr_names = np.append(self.table("attribute")["name"].to_numpy(dtype=object), "")
        out["attribute_name"] = attr_names[attr_pos]  # -1 picks the trailing ''
        vis_pos = self.lookup("sample_annotation", "visibility_token", "visibility", optional=True)
        levels = np.append(self.table("visibility")["level"].to_numpy(dtype=object), "")
        out["visibility_level"] = levels[vis_pos]
        smp_pos = self.lookup("sample_annotation", "sample_token", "sample")
        sample = self.table("sample")
        out["timestamp"] = sample["timestamp"].to_numpy()[smp_pos]
        out["scene_token"] = sample["scene_token"].to_numpy()[smp_pos]
        return out

    def keyframes(self, channel: str = "LIDAR_TOP") -> pd.DataFrame:
        """One row per sample: the key-frame sample_data of ``channel`` with its ego pose and
        calibrated sensor.

        Columns: ``sample_token``, ``sample_data_token``, ``timestamp`` (the sample's),
        ``ego_translation_{x,y,z}``, ``ego_rotation_{w,x,y,z}``, ``sensor_translation_{x,y,z}``,
        ``sensor_rotation_{w,x,y,z}`` (sensor relative to ego). Raises DataError when a sample
        has no key frame of ``channel``.
        """
        sd = self.table("sample_data")
        cs_pos = self.lookup("sample_data", "calibrated_sensor_token", "calibrated_sensor")
        sensor_pos = self.lookup("calibrated_sensor", "sensor_token", "sensor")
        channels = self.table("sensor")["channel"].to_numpy()[sensor_pos][cs_pos]
        keep = np.flatnonzero((channels == channel) & sd["is_key_frame"].to_numpy(dtype=bool))
        sample = self.table("sample")
        smp_pos = self.lookup("sample_data", "sample_token", "sample")[keep]
        order = np.full(len(sample), -1, dtype=np.int64)
        order[smp_pos] = keep
        if (order < 0).any():
            i = int(np.flatnonzero(order < 0)[0])
            raise DataError(
                f"{self.path('sample')}: record {i} (token {sample['token'].iloc[i]}) has no "
                f"key-frame {channel} record in {self.path('sample_data').name}"
            )
        ego_pos = self.lookup("sample_data", "ego_pose_token", "ego_pose")[order]
        ego = self.table("ego_pose")
        cs = self.table("calibrated_sensor")
        out = pd.DataFrame(
            {
                "sample_token": sample["token"].to_numpy(),
                "sample_data_token": sd["token"].to_numpy()[order],
                "timestamp": sample["timestamp"].to_numpy(),
            }
        )
        for comp in ("x", "y", "z"):
            out[f"ego_translation_{comp}"] = ego[f"translation_{comp}"].to_numpy()[ego_pos]
        for comp in ("w", "x", "y", "z"):
            out[f"ego_rotation_{comp}"] = ego[f"rotation_{comp}"].to_numpy()[ego_pos]
        for comp in ("x", "y", "z"):
            out[f"sensor_translation_{comp}"] = cs[f"translation_{comp}"].to_numpy()[cs_pos[order]]
        for comp in ("w", "x", "y", "z"):
            out[f"sensor_rotation_{comp}"] = cs[f"rotation_{comp}"].to_numpy()[cs_pos[order]]
        return out


__all__ = ["NuScenesTables", "available_versions", "parse_table"]
