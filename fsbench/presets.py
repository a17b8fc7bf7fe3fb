"""Named JSON presets shipped inside a package (``<package>/presets/<name>.json``), or a JSON file by path:
one reader for the model, TF and tracker configs (each parses the dict it returns)."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any

from fsbench.errors import ConfigError


def preset_names(package: str) -> list[str]:
    """Names of the presets shipped in ``package`` (``<package>/presets/<name>.json``), sorted."""
    folder = resources.files(package).joinpath("presets")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".json"))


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


__all__ = ["preset_names", "read_preset"]
