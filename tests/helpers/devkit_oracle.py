"""On-demand virtual environments holding reference implementations, used as test oracles:
the official nuScenes devkit (:data:`DEVKIT`; with motmetrics for its tracking evaluation:
:data:`TRACKING`) and Argoverse 2's ``av2`` package (:data:`AV2`).

``nuscenes-devkit==1.2.0`` pins ``numpy<2``, so it can never be a dependency of fsbench
itself.  Instead, tests that compare fsbench against the devkit run small scripts from
``tests/helpers/devkit_scripts/`` in a separate virtual environment that this module
builds the first time it is needed and then reuses.

The environment lives at ``$FSBENCH_ORACLE_VENV`` (default
``~/.cache/fsbench/oracle-nuscenes-devkit-1.2.0``).  It is built in a temporary sibling
directory, verified, and only then renamed into place, so an interrupted build never
leaves a half-installed environment behind that would be reused.  A marker file records
the requirements it was built from; changing :data:`ORACLE_REQUIREMENTS` rebuilds it.

Only ``python -m ...`` invocations of the environment's interpreter are supported: the
console scripts under ``bin/`` carry the temporary build path in their shebang lines.

Set ``FSBENCH_NO_ORACLE=1`` to report the oracle as unavailable without building it.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Final

ORACLE_REQUIREMENTS: Final[tuple[str, ...]] = (
    "nuscenes-devkit==1.2.0",
    "numpy<2",
    # opencv-python-headless>=4.12 requires numpy>=2; pinning below it spares pip a backtrack.
    "opencv-python-headless<4.12",
    "pyarrow<19",
)
"""Requirements installed into the oracle environment (the devkit's own deps come along)."""

ORACLE_IMPORTS: Final[tuple[str, ...]] = (
    "from nuscenes import NuScenes",
    "from nuscenes.eval.detection.evaluate import DetectionEval",
    "from nuscenes.eval.common.config import config_factory",
    "from nuscenes.prediction import PredictHelper",
    "import pyarrow",
)
"""Statements that must succeed in a freshly built environment before it is accepted."""

SCRIPTS_DIR: Final[Path] = Path(__file__).resolve().parent / "devkit_scripts"
"""Folder of the scripts that :func:`run_oracle` runs."""

VENV_ENV_VAR: Final[str] = "FSBENCH_ORACLE_VENV"
DISABLE_ENV_VAR: Final[str] = "FSBENCH_NO_ORACLE"
DEFAULT_VENV: Final[Path] = Path("~/.cache/fsbench/oracle-nuscenes-devkit-1.2.0")


@dataclass(frozen=True)
class OracleSpec:
    """One oracle environment: what pip installs (one ``pip install`` per step), what must then
    import, where it lives and which scripts it runs."""

    name: str
    install_steps: tuple[tuple[str, ...], ...]
    imports: tuple[str, ...]
    venv_env_var: str
    default_venv: Path
    scripts_dir: Path


DEVKIT: Final[OracleSpec] = OracleSpec("nuscenes-devkit 1.2.0", (ORACLE_REQUIREMENTS,), ORACLE_IMPORTS, VENV_ENV_VAR,
                                       DEFAULT_VENV, SCRIPTS_DIR)
AV2: Final[OracleSpec] = OracleSpec(
    "av2 0.3.6",
    # a plain `pip install av2` pulls a multi-GB CUDA torch; the forecasting evaluation needs none of it
    (("--no-deps", "av2==0.3.6"),
     ("numpy", "scipy", "click", "tqdm", "joblib", "universal-pathlib", "opencv-python-headless", "pillow", "pandas",
      "pyarrow", "matplotlib", "numba")),
    ("from av2.evaluation.forecasting.eval import evaluate",),
    "FSBENCH_AV2_ORACLE_VENV", Path("~/.cache/fsbench/oracle-av2-0.3.6"),
    Path(__file__).resolve().parent / "av2_scripts")
TRACKING: Final[OracleSpec] = OracleSpec(
    "nuscenes-devkit 1.2.0 tracking",
    # the devkit declares no motmetrics; its tracking code is written for 1.4.0 (1.1.3 does not import on
    # Python 3.11), which needs pandas
    ((*ORACLE_REQUIREMENTS, "motmetrics==1.4.0", "pandas<2.3"),),
    (*ORACLE_IMPORTS, "from nuscenes.eval.tracking.evaluate import TrackingEval", "import motmetrics"),
    "FSBENCH_TRACKING_ORACLE_VENV", Path("~/.cache/fsbench/oracle-nuscenes-devkit-1.2.0-tracking"), SCRIPTS_DIR)
"""The devkit with motmetrics, for ``TrackingEval`` (its own venv: the plain devkit oracle stays as it is)."""
MARKER_NAME: Final[str] = "fsbench-oracle.json"
PIP_TIMEOUT_S: Final[float] = 1800.0
TAIL_CHARS: Final[int] = 4000

NETWORK_FAILURE_PATTERNS: Final[tuple[str, ...]] = (
    "Could not find a version that satisfies",
    "No matching distribution found",
    "Failed to establish a new connection",
    "Temporary failure in name resolution",
    "Name or service not known",
    "Network is unreachable",
    "Connection refused",
    "Connection reset by peer",
    "Max retries exceeded",
    "ConnectTimeoutError",
    "ReadTimeoutError",
    "Read timed out",
    "ProxyError",
)
"""Fragments of pip output that mean the package registry could not be reached."""


class OracleUnavailable(Exception):
    """The oracle environment cannot be built here (no registry access, or disabled)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class OracleScriptError(subprocess.CalledProcessError):
    """An oracle script exited non-zero; the message carries the tail of its stderr."""

    def __str__(self) -> str:
        stderr = self.stderr if isinstance(self.stderr, str) else ""
        return f"{super().__str__()}\n--- stderr (tail) ---\n{_tail(stderr)}"


def venv_dir(spec: OracleSpec = DEVKIT) -> Path:
    """Return where the oracle environment lives (``$FSBENCH_ORACLE_VENV`` or the default)."""
    configured = os.environ.get(spec.venv_env_var)
    return Path(configured or spec.default_venv).expanduser().absolute()


def oracle_python(spec: OracleSpec = DEVKIT) -> Path:
    """Return the oracle environment's interpreter, building the environment if needed.

    Raises:
        OracleUnavailable: the package registry could not be reached (or the oracle is
            disabled through ``$FSBENCH_NO_ORACLE``).
        RuntimeError: the build failed for any other reason.
    """
    if os.environ.get(DISABLE_ENV_VAR, "") not in ("", "0"):
        raise OracleUnavailable(f"devkit oracle disabled by ${DISABLE_ENV_VAR}")
    target = venv_dir(spec)
    if _is_current(target, spec):
        return _python_of(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    with _build_lock(target):
        # Another process may have finished the build while this one waited for the lock.
        if not _is_current(target, spec):
            _build(target, spec)
    return _python_of(target)


def run_oracle(
    script: str, *args: str | os.PathLike[str], timeout_s: float = 1800, spec: OracleSpec = DEVKIT
) -> subprocess.CompletedProcess[str]:
    """Run ``tests/helpers/devkit_scripts/<script>`` with the oracle interpreter.

    Args:
        script: File name of the script inside :data:`SCRIPTS_DIR`.
        *args: Command-line arguments passed to the script.
        timeout_s: Wall-clock limit for the script.

    Returns:
        The completed process, with text stdout and stderr captured.

    Raises:
        FileNotFoundError: no such script.
        OracleUnavailable: the oracle environment cannot be built here.
        OracleScriptError: the script exited non-zero.
        subprocess.TimeoutExpired: the script ran past ``timeout_s``.
    """
    path = spec.scripts_dir / script
    if not path.is_file():
        raise FileNotFoundError(f"no oracle script {path}")
    python = oracle_python(spec)
    command = [str(python), str(path), *(os.fspath(arg) for arg in args)]
    proc = subprocess.run(
        command,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env=_clean_env(),
        check=False,
    )
    if proc.returncode != 0:
        raise OracleScriptError(proc.returncode, command, output=proc.stdout, stderr=proc.stderr)
    return proc


def _python_of(venv: Path) -> Path:
    return venv / "bin" / "python"


def _marker_content(spec: OracleSpec = DEVKIT) -> dict[str, object]:
    if spec is DEVKIT:  # the layout of the markers written before there were two oracles
        return {"requirements": list(ORACLE_REQUIREMENTS), "python": sys.version.split()[0]}
    return {"install_steps": [list(step) for step in spec.install_steps], "python": sys.version.split()[0]}


def _is_current(venv: Path, spec: OracleSpec = DEVKIT) -> bool:
    """Whether ``venv`` is a finished build made from the current requirements."""
    if not _python_of(venv).exists():
        return False
    try:
        recorded = json.loads((venv / MARKER_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return bool(recorded == _marker_content(spec))


@contextmanager
def _build_lock(target: Path) -> Iterator[None]:
    """Hold an exclusive lock so concurrent test processes build the environment once."""
    lock_path = target.with_name(target.name + ".lock")
    with open(lock_path, "w", encoding="utf-8") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _clean_env() -> dict[str, str]:
    """Environment for oracle subprocesses: nothing of the caller's virtualenv leaks in."""
    env = {
        key: value
        for key, value in os.environ.items()
        if key not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP")
    }
    env["PYTHONNOUSERSITE"] = "1"
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env["PIP_NO_INPUT"] = "1"
    env["MPLBACKEND"] = "Agg"
    return env


def _tail(text: str, limit: int = TAIL_CHARS) -> str:
    return text if len(text) <= limit else "..." + text[-limit:]


def _run_step(command: list[str], env: Mapping[str, str], timeout_s: float) -> tuple[int, str]:
    """Run one build step, returning its exit code and combined output."""
    try:
        proc = subprocess.run(
            command,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=dict(env),
            timeout=timeout_s,
            check=False,
        )
    except subprocess.TimeoutExpired as exc:
        output = exc.output if isinstance(exc.output, str) else ""
        raise RuntimeError(
            f"oracle build step timed out after {timeout_s:.0f}s: {command}\n{_tail(output)}"
        ) from exc
    return proc.returncode, proc.stdout


def _build(target: Path, spec: OracleSpec = DEVKIT) -> None:
    """Build the environment in a temporary sibling of ``target``, then move it into place."""
    build_dir = Path(tempfile.mkdtemp(prefix=target.name + ".build-", dir=target.parent))
    try:
        env = _clean_env()
        rc, out = _run_step([sys.executable, "-m", "venv", str(build_dir)], env, 600)
        if rc != 0:
            raise RuntimeError(f"creating the oracle venv failed (rc={rc}):\n{_tail(out)}")
        python = str(_python_of(build_dir))
        for step in spec.install_steps:
            pip_cmd = [python, "-m", "pip", "install", "--progress-bar", "off", *step]
            rc, out = _run_step(pip_cmd, env, PIP_TIMEOUT_S)
            if rc != 0:
                hits = [pattern for pattern in NETWORK_FAILURE_PATTERNS if pattern in out]
                if hits:
                    raise OracleUnavailable(
                        f"cannot install the {spec.name} oracle ({hits[0]!r}); pip output tail:\n"
                        + _tail(out, 1500)
                    )
                raise RuntimeError(f"pip install of the {spec.name} oracle failed (rc={rc}):\n{_tail(out)}")
        rc, out = _run_step([python, "-c", "; ".join(spec.imports)], env, 600)
        if rc != 0:
            raise RuntimeError(f"the freshly built {spec.name} oracle does not import:\n{_tail(out)}")
        marker = json.dumps(_marker_content(spec), indent=1) + "\n"
        (build_dir / MARKER_NAME).write_text(marker, encoding="utf-8")
        _replace_dir(build_dir, target)
    except BaseException:
        shutil.rmtree(build_dir, ignore_errors=True)
        raise


def _replace_dir(new: Path, target: Path) -> None:
    """Move ``new`` to ``target``, discarding any stale directory already there."""
    if target.exists() or target.is_symlink():
        stale = Path(tempfile.mkdtemp(prefix=target.name + ".stale-", dir=target.parent))
        os.replace(target, stale / "old")
        shutil.rmtree(stale, ignore_errors=True)
    os.replace(new, target)
