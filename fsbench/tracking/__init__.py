"""Multi-object tracking over detections: the streaming greedy centre-distance tracker
(:mod:`fsbench.tracking.tracker`), its configuration and presets (:mod:`fsbench.tracking.config`)
and runs over whole detection sets (:mod:`fsbench.tracking.sequences`)."""

from fsbench.tracking.config import TrackerConfig, load_tracker_config, preset_names
from fsbench.tracking.sequences import track_detections
from fsbench.tracking.tracker import Tracker, TrackHistory

__all__ = ["TrackHistory", "Tracker", "TrackerConfig", "load_tracker_config", "preset_names", "track_detections"]
