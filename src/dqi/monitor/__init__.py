"""The online monitor: smoothing and alarms (`core`), video sources (`video`), `dqi monitor` (`command`)
and the thresholds it runs at (`operating_points`). Torch-free.
"""

from __future__ import annotations

from dqi.monitor.core import AlarmEvent, FrameRecord, LatencyStats, Monitor, MonitorConfig, replay

__all__ = ["AlarmEvent", "FrameRecord", "MonitorConfig", "Monitor", "LatencyStats", "replay"]
