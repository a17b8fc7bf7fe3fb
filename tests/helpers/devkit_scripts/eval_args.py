"""The command line the evaluation oracle scripts share (``detection_eval.py``, ``tracking_eval.py``)."""

from __future__ import annotations

import argparse


def eval_arguments(doc: str) -> argparse.Namespace:
    """``DATAROOT VERSION EVAL_SET RESULT_JSON OUT_DIR``, parsed from the command line; ``doc`` the
    script's docstring (its first line is the description)."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    for name in ("dataroot", "version", "eval_set", "result_json", "out_dir"):
        parser.add_argument(name)
    return parser.parse_args()
