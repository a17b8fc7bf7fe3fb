"""Multi-object tracking over detections: the streaming greedy centre-distance tracker
(:mod:`fsbench.tracking.tracker`), its configuration and presets (:mod:`fsbench.tracking.config`),
runs over whole detection sets (:mod:`fsbench.tracking.sequences`) and CLEAR-MOT counts
(:mod:`fsbench.tracking.metrics`). See docs/tracking.md."""

from fsbench.tracking.config import TrackerConfig, load_tracker_config, preset_names
from fsbench.tracking.metrics import MotCounts, mot_counts
from fsbench.tracking.sequences import track_detections
from fsbench.tracking.tracker import Tracker, TrackHistory

__all__ = ["MotCounts", "TrackHistory", "Tracker", "TrackerConfig", "load_tracker_config", "mot_counts",
           "preset_names", "track_detections"]
