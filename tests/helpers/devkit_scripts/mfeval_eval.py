"""Oracle script: valeoai/MFEval's ``eval.py`` (9c41e1f) on a result file, over a given world.

Usage: mfeval_eval.py EVAL_PY DATAROOT VERSION RESULT.json AGENTS.json MODES OUT.json

EVAL_PY is MFEval's own ``eval.py`` (not part of fsbench: the test finds it through
``$FSBENCH_MFEVAL_EVAL``). It is imported as a module; ``get_prediction_challenge_split`` is
replaced by the list of ``{instance}_{sample}`` tokens in AGENTS.json (the agents a synthetic
world has instead of the challenge's val split), ``cfg.pred_traj_num`` set to MODES, and its
3-decimal rounding switched off; then ``PredictionEval(...).main()`` runs on
``NuScenes(VERSION, DATAROOT)`` and its summary is written as JSON. Runs inside the devkit
oracle virtual environment only.
"""

import builtins
import importlib.util
import json
import os
import sys

os.environ.setdefault("MPLBACKEND", "Agg")

from nuscenes import NuScenes
from nuscenes.prediction import PredictHelper


def main() -> None:
    eval_py, dataroot, version, result, agents, modes, out = sys.argv[1:8]
    spec = importlib.util.spec_from_file_location("mfeval_eval", eval_py)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    with open(agents) as f:
        tokens = json.load(f)
    module.get_prediction_challenge_split = lambda split, dataroot=None: list(tokens)
    module.cfg.pred_traj_num = int(modes)
    module.round = lambda value, ndigits=None: float(value) if ndigits is not None else builtins.round(value)
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    evaluator = module.PredictionEval(result_path=result, output_dir=os.path.dirname(out), nuscenes=nusc,
                                      helper=PredictHelper(nusc))
    summary = evaluator.main()
    with open(out, "w") as f:
        json.dump(summary, f)


if __name__ == "__main__":
    main()
