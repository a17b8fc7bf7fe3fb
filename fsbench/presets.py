"""Named JSON presets shipped inside a package (``<package>/presets/<name>.json``), or a JSON file by path:
one reader for the model, TF and tracker configs (each parses the dict it returns), and ``section``, the
parser of one JSON section of a config into its dataclass (ForeSight's and TF's)."""

from __future__ import annotations

import dataclasses
import json
from importlib import resources
from pathlib import Path
from typing import Any

from fsbench.errors import ConfigError


def preset_names(package: str, folder: str = "presets") -> list[str]:
    """Names of the presets shipped in ``package`` (``<package>/<folder>/<name>.json``), sorted."""
    return sorted(p.name[:-5] for p in resources.files(package).joinpath(folder).iterdir() if p.name.endswith(".json"))


def shipped_json(package: str, folder: str, name: str, kind: str) -> Any:
    """The parsed JSON of the preset ``name`` shipped in ``<package>/<folder>/`` (the evaluation
    configs of the devkit, e.g. ``configs/``); ConfigError naming the ``kind`` and listing the
    known ones for another name."""
    names = preset_names(package, folder)
    if name not in names:
        raise ConfigError(f"unknown {kind} {name!r}; known: {', '.join(names)}")
    return json.loads(resources.files(package).joinpath(f"{folder}/{name}.json").read_text())


def read_preset(package: str, name_or_path: str | Path, kind: str) -> tuple[Any, str]:
    """The parsed JSON of a shipped preset by name, or of a file by path (a ``.json`` name or an
    existing file), and its source for messages (``"<kind> preset <name>"`` or the path). ``kind``
    names the config in errors ("ForeSight", "TF", "tracker"): a missing file, an unknown preset
    (listing the known ones) or invalid JSON raise ConfigError."""
    path = Path(name_or_path)
    if path.suffix == ".json" or path.is_file():
        if not path.is_file():
            raise ConfigError(f"{path}: no such {kind} config file")
        text, source = path.read_text(), str(path)
    else:
        known = preset_names(package)
        if str(name_or_path) not in known:
            raise ConfigError(f"unknown {kind} preset {str(name_or_path)!r} (known: {', '.join(known)}; "
                              "or give a .json path)")
        source = f"{kind} preset {name_or_path}"
        text = resources.files(package).joinpath(f"presets/{name_or_path}.json").read_text()
    try:
        return json.loads(text), source
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{source}: not valid JSON ({exc})") from None


def section(name: str, cls: type, raw: Any, source: str, defaults: dict[str, Any] | None = None) -> Any:
    """``cls(**raw)`` for the JSON section ``name`` of a config (a frozen dataclass ``cls``): ``raw`` must be
    an object whose keys are fields of ``cls`` (ConfigError naming ``source`` and the first unknown
    ``name.key`` otherwise); JSON lists become tuples; ``defaults`` (field values) fill the keys ``raw``
    leaves out (else the dataclass defaults do)."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: {name} must be a JSON object, got {type(raw).__name__}")
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - fields)
    if unknown:
        raise ConfigError(f"{source}: unknown key {name}.{unknown[0]} (known: {', '.join(sorted(fields))})")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in ((defaults or {}) | raw).items()}
    return cls(**values)


__all__ = ["preset_names", "read_preset", "section", "shipped_json"]
