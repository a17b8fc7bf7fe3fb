"""How much the tests that train depend on the CPU's floating-point path.

Usage::

    python benchmarks/train_test_spread.py [--tests tests/models tests/ablate] [--out /tmp/train-spread]

A seeded training run is deterministic on one machine, but another CPU picks other kernels (vector
width, fused multiply-add, summation order), and a trajectory that crosses a plateau can end far from
where it ended on the machine the test was written on. This script runs the given tests once per
variant of the floating-point path this machine can reach:

- ``ATEN_CPU_CAPABILITY``: every ATen kernel set up to the CPU's own (``default``, the portable
  scalar kernels, then ``avx2`` / ``avx512`` on x86-64);
- ``OMP_NUM_THREADS`` 1 and 2;
- ``torch.use_deterministic_algorithms(True)`` on the CPU's own kernels.

Each test that trains records the quantity its assertion bounds through pytest's ``record_property``
(for example ``loss_ratio``, the final over the first loss); the script reads them back from each
run's JUnit XML and prints one Markdown table: a row per test and quantity, a column per variant,
and the failures. The margins in the tests are chosen against this table (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
X86_CAPABILITIES = ("default", "avx2", "avx512")
DETERMINISTIC = "import sys, pytest, torch; torch.use_deterministic_algorithms(True); sys.exit(pytest.main(sys.argv[1:]))"


def capabilities() -> list[str]:
    """The ATen kernel sets this CPU can run: every x86-64 level up to its own, or just its own elsewhere."""
    own = torch.backends.cpu.get_cpu_capability().lower()
    if own in X86_CAPABILITIES:
        return list(X86_CAPABILITIES[:X86_CAPABILITIES.index(own) + 1])
    return ["default", own] if own != "default" else ["default"]


def variants() -> list[tuple[str, dict[str, str], bool]]:
    """(label, environment, deterministic) for every run."""
    out = [(f"{cap}, {t} thr", {"ATEN_CPU_CAPABILITY": cap, "OMP_NUM_THREADS": str(t)}, False)
           for cap in capabilities() for t in (1, 2)]
    own = capabilities()[-1]
    out.append((f"{own}, 2 thr, deterministic", {"ATEN_CPU_CAPABILITY": own, "OMP_NUM_THREADS": "2"}, True))
    return out


def run(tests: list[str], xml: Path, env: dict[str, str], deterministic: bool) -> None:
    """One pytest run of ``tests`` under ``env``, its JUnit XML written to ``xml``."""
    args = ["-q", "-p", "no:cacheprovider", f"--junitxml={xml}", *tests]
    cmd = [sys.executable, "-c", DETERMINISTIC, *args] if deterministic else [sys.executable, "-m", "pytest", *args]
    subprocess.run(cmd, cwd=ROOT, env=os.environ | env, check=False, stdout=subprocess.DEVNULL)


def recorded(xml: Path) -> dict[tuple[str, str], str]:
    """{(test, quantity or 'outcome'): value} of one run's JUnit XML: the recorded properties, and the
    outcome of every test that recorded one or failed."""
    found: dict[tuple[str, str], str] = {}
    for case in ET.parse(xml).getroot().iter("testcase"):
        name = f"{case.get('classname', '').removeprefix('tests.')}::{case.get('name')}"
        failed = case.find("failure") is not None or case.find("error") is not None
        props = case.find("properties")
        for prop in [] if props is None else props.iter("property"):
            found[(name, prop.get("name", ""))] = f"{float(prop.get('value', 'nan')):.4f}"
        if failed or props is not None:
            found[(name, "outcome")] = "FAILED" if failed else "passed"
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tests", nargs="+", default=["tests/models", "tests/ablate"])
    parser.add_argument("--out", type=Path, default=Path("/tmp/train-spread"))
    parser.add_argument("--reuse", action="store_true", help="Tabulate the XML files of an earlier run in --out.")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    labels, results = [], []
    for label, env, deterministic in variants():
        xml = args.out / (label.replace(", ", "_").replace(" ", "-") + ".xml")
        if not args.reuse:
            print(f"running {label} ...", file=sys.stderr, flush=True)
            run(args.tests, xml, env, deterministic)
        labels.append(label)
        results.append(recorded(xml))
    keys = sorted({k for r in results for k in r})
    print("| test | quantity | " + " | ".join(labels) + " |")
    print("|---|---|" + "---|" * len(labels))
    for test, quantity in keys:
        cells = [r.get((test, quantity), "-") for r in results]
        print(f"| {test} | {quantity} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
