"""Read the JSON tables of a nuScenes dataroot/version into columnar pandas tables.

Every table is parsed once (:mod:`fsbench.nuscenes.jsonio`) into one column per field; vector
fields become one float64 column per component (see :mod:`fsbench.nuscenes.schema`). Joins between tables go through
:meth:`NuScenesTables.lookup`, a vectorised token -> row index map that raises a
:class:`~fsbench.errors.DataError` naming the table, the record and the field when a token points
at nothing.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Final

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from fsbench.errors import DataError
from fsbench.nuscenes.categories import CATEGORY_TO_DETECTION_CLASS
from fsbench.nuscenes.jsonio import EVERYTHING, Selection, read_table, sha256_of
from fsbench.nuscenes.schema import SCHEMAS, TABLE_NAMES, VECTOR_COMPONENTS
from fsbench.threads import Task
from fsbench.typing import IntArray

log = logging.getLogger(__name__)


def available_versions(dataroot: Path) -> list[str]:
    """Sub-folders of ``dataroot`` that look like a nuScenes version (they hold scene.json), hidden
    ones (a name starting with a dot: an editor's or a crashed copy's) left out."""
    if not dataroot.is_dir():
        return []
    return sorted(p.name for p in dataroot.iterdir() if not p.name.startswith(".") and (p / "scene.json").is_file())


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
        self._tables: dict[Any, pd.DataFrame] = {}
        self._checksums: dict[str, Task[str]] = {}
        self._indexes: dict[str, pa.Array] = {}

    # ------------------------------------------------------------------ raw tables
    def path(self, name: str) -> Path:
        return self.table_root / f"{name}.json"

    def table(self, name: str) -> pd.DataFrame:
        """The columnar table ``name`` (one of :data:`~fsbench.nuscenes.schema.TABLE_NAMES`)."""
        return self.subset(name, EVERYTHING)

    def subset(self, name: str, selection: Selection) -> pd.DataFrame:
        """The records and fields of table ``name`` that ``selection`` keeps (cached)."""
        if name not in SCHEMAS:
            raise KeyError(f"unknown nuScenes table {name!r}; known: {', '.join(TABLE_NAMES)}")
        key = name if selection.is_everything else (name, selection)
        if key not in self._tables:
            if name in self._tables:  # the whole table is already there
                self._tables[key] = _select(self._tables[name], selection)
                return self._tables[key]
            path = self.path(name)
            if not path.is_file():
                raise DataError(f"{path}: table '{name}' is missing from {self.table_root}")
            if name not in self._checksums:  # hashed in a thread (hashlib releases the GIL)
                self._checksums[name] = Task("sha256", sha256_of, path)
            columns = read_table(path, SCHEMAS[name], selection)
            order = [c for c in SCHEMAS[name].columns() if c in columns]  # the columns in schema order
            self._tables[key] = pd.DataFrame(columns, columns=order)
            log.debug("read %s: %d records kept", path, len(self._tables[key]))
        return self._tables[key]

    @property
    def checksums(self) -> dict[str, str]:
        """sha256 of every table read so far, by table name."""
        return {name: digest.result() for name, digest in sorted(self._checksums.items())}

    def index(self, name: str) -> pa.Array:
        """Tokens of table ``name`` as an Arrow array; raises DataError on duplicate tokens."""
        if name not in self._indexes:
            self._indexes[name] = unique_tokens(self.path(name), self.table(name)["token"])
        return self._indexes[name]

    def lookup(self, source: str, field: str, target: str, *, optional: bool = False) -> IntArray:
        """Row index in ``target`` of every token in column ``field`` of table ``source``.

        Empty strings map to -1 when ``optional``; any other token that matches no record raises
        DataError naming the source file, the record and the field.
        """
        return self.resolve(source, self.table(source), field, target, optional=optional)

    def lookups(self, source: str, fields: tuple[str, ...], target: str, *,
                optional: bool = False) -> list[IntArray]:
        """:meth:`lookup` of several fields of ``source`` against ``target`` with one hash pass.

        The target's tokens and every field are dictionary-encoded together (target first), so
        that one hash table serves them all: the target's tokens are unique exactly when they
        take the codes 0..T-1, and a code of T or more is a token that matches no record. Any
        irregularity (duplicates, nulls, a dangling token) goes through :meth:`lookup`, which
        raises the same errors as ever.
        """
        frame, target_frame = self.table(source), self.table(target)
        n = len(target_frame)
        arrays = [pa.array(target_frame["token"], type=pa.string(), from_pandas=True)]
        arrays += [pa.array(frame[f], type=pa.string(), from_pandas=True) for f in fields]
        chunks = pc.dictionary_encode(pa.chunked_array(arrays)).chunks
        codes = [c.indices for c in chunks]
        if (any(c.null_count for c in codes) or len(codes) != len(arrays)
                or not np.array_equal(codes[0].to_numpy(), np.arange(n))):
            return [self.lookup(source, f, target, optional=optional) for f in fields]
        out = []
        for values, code in zip(arrays[1:], codes[1:]):
            pos = code.to_numpy().astype(np.int64)
            dangling = pos >= n
            pos[dangling] = -1
            if dangling.any():
                empty = pc.equal(values, "").to_numpy(zero_copy_only=False)
                if not optional or (dangling & ~empty).any():
                    return [self.lookup(source, f, target, optional=optional) for f in fields]
            out.append(pos)
        return out

    def resolve(self, source: str, frame: pd.DataFrame, field: str, target: str, *,
                target_frame: pd.DataFrame | None = None, optional: bool = False) -> IntArray:
        """:meth:`lookup` for the rows of ``frame`` (a table of ``source`` or a subset of it)
        against ``target_frame`` (default: the whole ``target`` table)."""
        col = frame[field]
        tokens = self.index(target) if target_frame is None else unique_tokens(self.path(target), target_frame["token"])
        pos = positions(tokens, col)
        bad = pos < 0
        if optional:
            bad &= (col != "").to_numpy()
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            whole = frame is self._tables.get(source)
            where = f"record {i} (token {frame['token'].iloc[i]})" if whole else f"record with token {frame['token'].iloc[i]}"
            raise DataError(
                f"{self.path(source)}: {where} field '{field}' = {col.iloc[i]!r} matches no record "
                f"of {self.path(target).name}"
            )
        return pos.astype(np.int64)

    def check_list_references(self, source: str, field: str, target: str,
                              lists: pa.ListArray | None = None) -> None:
        """Check every token of the list field ``field`` of ``source`` against ``target``."""
        lists = token_lists(self.table(source)[field]) if lists is None else lists
        flat = pc.list_flatten(lists)
        pos = pc.index_in(flat, value_set=self.index(target))
        if pos.null_count:
            j = int(np.flatnonzero(pos.is_null().to_numpy(zero_copy_only=False))[0])
            i = int(pc.list_parent_indices(lists)[j].as_py())
            raise DataError(
                f"{self.path(source)}: record {i} (token {self.table(source)['token'].iloc[i]}) "
                f"field '{field}' holds {flat[j].as_py()!r}, which matches no record of "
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
        out = self.table("scene").copy()
        logs = self.table("log")
        pos = self.lookup("scene", "log_token", "log")
        out["location"] = logs["location"].to_numpy()[pos]
        out["vehicle"] = logs["vehicle"].to_numpy()[pos]
        return out

    def samples(self) -> pd.DataFrame:
        """sample table with scene name and the sample's index within its scene (time order)."""
        pos = self.lookup("sample", "scene_token", "scene")
        out = self.table("sample").copy()
        out["scene_name"] = self.table("scene")["name"].to_numpy()[pos]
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
        cat_names = self.table("category")["name"]
        out["category_name"] = _pick(cat_names, cat_pos[inst_pos])
        out["detection_class"] = _pick(cat_names.map(CATEGORY_TO_DETECTION_CLASS), cat_pos[inst_pos])
        attr_lists = token_lists(ann["attribute_tokens"])
        num_attributes = pc.list_value_length(attr_lists).to_numpy(zero_copy_only=False).astype(np.int64)
        out["num_attributes"] = num_attributes
        self.check_list_references("sample_annotation", "attribute_tokens", "attribute", attr_lists)
        # the first attribute of each annotation (the devkit's DetectionBox takes that one)
        attr_pos = np.full(len(ann), -1, dtype=np.int64)
        attr_pos[num_attributes > 0] = positions(self.index("attribute"),
                                                 pc.list_flatten(pc.list_slice(attr_lists, 0, 1)))
        out["attribute_name"] = _pick(self.table("attribute")["name"], attr_pos, missing="")
        vis_pos = self.lookup("sample_annotation", "visibility_token", "visibility", optional=True)
        out["visibility_level"] = _pick(self.table("visibility")["level"], vis_pos, missing="")
        smp_pos = self.lookup("sample_annotation", "sample_token", "sample")
        sample = self.table("sample")
        out["timestamp"] = sample["timestamp"].to_numpy()[smp_pos]
        out["scene_token"] = _pick(sample["scene_token"], smp_pos)
        return out

    def keyframes(self, channel: str = "LIDAR_TOP") -> pd.DataFrame:
        """One row per sample: the key-frame sample_data of ``channel`` with its ego pose and
        calibrated sensor.

        Reads only the key-frame records of sample_data and the ego poses they use, so that it
        stays fast on tables of the real dataset's size.

        Columns: ``sample_token``, ``sample_data_token``, ``timestamp`` (the sample's),
        ``ego_translation_{x,y,z}``, ``ego_rotation_{w,x,y,z}``, ``sensor_translation_{x,y,z}``,
        ``sensor_rotation_{w,x,y,z}`` (sensor relative to ego). Raises DataError when a sample
        has no key frame of ``channel``.
        """
        sensor_pos = self.lookup("calibrated_sensor", "sensor_token", "sensor")
        cs = self.table("calibrated_sensor")
        cs_channel = self.table("sensor")["channel"].to_numpy()[sensor_pos]
        wanted = frozenset(cs["token"].to_numpy()[cs_channel == channel])
        sd = self.subset("sample_data", Selection(fields=KEYFRAME_FIELDS, flag="is_key_frame",
                                                  value_in=("calibrated_sensor_token", wanted)))
        cs_pos = self.resolve("sample_data", sd, "calibrated_sensor_token", "calibrated_sensor")
        sample = self.table("sample")
        smp_pos = self.resolve("sample_data", sd, "sample_token", "sample")
        order = np.full(len(sample), -1, dtype=np.int64)
        order[smp_pos] = np.arange(len(sd))
        if (order < 0).any():
            i = int(np.flatnonzero(order < 0)[0])
            raise DataError(
                f"{self.path('sample')}: record {i} (token {sample['token'].iloc[i]}) has no "
                f"key-frame {channel} record in {self.path('sample_data').name}"
            )
        key_sd = sd.iloc[order].reset_index(drop=True)
        ego = self.subset("ego_pose", Selection(token_in=frozenset(key_sd["ego_pose_token"])))
        ego_pos = self.resolve("sample_data", key_sd, "ego_pose_token", "ego_pose", target_frame=ego)
        out = {"sample_token": sample["token"].to_numpy(), "sample_data_token": key_sd["token"].to_numpy(),
               "timestamp": sample["timestamp"].to_numpy()}
        for prefix, frame, pos in (("ego", ego, ego_pos), ("sensor", cs, cs_pos[order])):
            for field in ("translation", "rotation"):
                for comp in VECTOR_COMPONENTS[field]:
                    out[f"{prefix}_{field}_{comp}"] = frame[f"{field}_{comp}"].to_numpy()[pos]
        return pd.DataFrame(out)


def _pick(values: pd.Series, pos: IntArray, missing: str | None = None) -> pd.Series:
    """``values[pos]`` as a string column, built in Arrow (no Python object per row); ``pos``
    -1 gives ``missing``."""
    arr = pa.array(values, type=pa.string(), from_pandas=True)
    if missing is not None:
        arr = pa.concat_arrays([arr, pa.array([missing], pa.string())])
        pos = np.where(pos < 0, len(arr) - 1, pos)
    return arr.take(pa.array(pos)).to_pandas()


def unique_tokens(path: Path, tokens: pd.Series) -> pa.Array:
    """``tokens`` as an Arrow string array, checked to be unique (DataError names a duplicate)."""
    arr = pa.array(tokens, type=pa.string(), from_pandas=True)
    if pc.count_distinct(arr).as_py() != len(arr):
        counts = pc.value_counts(arr)
        dup = next(v for v, c in zip(counts.field("values").to_pylist(), counts.field("counts").to_pylist()) if c > 1)
        raise DataError(f"{path}: token {dup} appears in more than one record")
    return arr


def token_lists(series: pd.Series) -> pa.ListArray:
    """A list-of-tokens column (Arrow-backed or Python lists) as one Arrow list array."""
    arr = pa.array(series, type=pa.list_(pa.string()), from_pandas=True)
    return arr.combine_chunks() if isinstance(arr, pa.ChunkedArray) else arr


def positions(tokens: pa.Array, values: pd.Series | pa.Array) -> IntArray:
    """Position of each value in ``tokens`` (unique), -1 where absent."""
    if not isinstance(values, pa.Array):
        values = pa.array(values, type=pa.string(), from_pandas=True)
    found = pc.index_in(values, value_set=tokens)
    return found.fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64)


KEYFRAME_FIELDS: Final[tuple[str, ...]] = (
    "token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp", "is_key_frame")


def _select(frame: pd.DataFrame, selection: Selection) -> pd.DataFrame:
    out = frame[selection.mask(frame.__getitem__, len(frame))].reset_index(drop=True)
    if selection.fields is not None:
        schema_cols = [c for c in out.columns if c in selection.fields or c.rsplit("_", 1)[0] in selection.fields]
        out = out[schema_cols]
    return out


__all__ = ["NuScenesTables", "available_versions"]
