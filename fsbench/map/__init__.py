"""The HD map layer: nuScenes map expansion files (v1.3) read into lane graphs (docs/formats.md,
"HD map"): ``expansion`` (the reader and its checks), ``arcline`` (the devkit's discretisation),
``graph`` (the lane-graph tables), ``query`` (nearest nodes, successors, the lane of a pose),
``build`` (every map of a ground truth's scenes, written beside it)."""
