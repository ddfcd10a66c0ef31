"""The lab's rerun recordings: a train job's (:mod:`~app.recording.train`, laid out by :mod:`~app.recording.layout`),
an explore run's (:mod:`~app.recording.explore`), how a scene's bodies and trajectories are drawn in them
(:mod:`~app.recording.trajectories`, shared with the 3-D scene's recorder), and checking an ``.rrd``
(:mod:`~app.recording.rrd`)."""

from app.recording.layout import ARROW_METRES, TRAIN_LEGEND, metric_entity_path, rpy_to_quaternion
from app.recording.rrd import verify_rrd
from app.recording.train import TrainRecorder
from app.viewer import JOB_RECORDING, RecordingError

__all__ = [
    "ARROW_METRES",
    "JOB_RECORDING",
    "TRAIN_LEGEND",
    "RecordingError",
    "TrainRecorder",
    "metric_entity_path",
    "rpy_to_quaternion",
    "verify_rrd",
]
