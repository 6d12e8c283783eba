"""Online slip detection: the detector fed message by message, and bag replay in real time."""

from slipviz.online.detector import STAGES, AudioChunk, OnlineCounters, OnlineDetector, TickScore, latency_percentiles
from slipviz.online.replay import AlarmOnset, ReplayError, ReplaySink, TrialReplay, replay, replay_recording

__all__ = [
    "STAGES", "AlarmOnset", "AudioChunk", "OnlineCounters", "OnlineDetector", "ReplayError", "ReplaySink", "TickScore",
    "TrialReplay", "latency_percentiles", "replay", "replay_recording",
]
