"""The online monitor: smoothing and alarms (`core`), a whole stream (`stream.monitor_source`), video sources
(`video`), `dqi monitor` (`command`) and the thresholds it runs at (`operating_points`). Torch-free.
"""

from __future__ import annotations

from dqi.monitor.core import AlarmEvent, FrameRecord, LatencyStats, Monitor, MonitorConfig, replay
from dqi.monitor.stream import StreamResult, monitor_source

__all__ = ["AlarmEvent", "FrameRecord", "MonitorConfig", "Monitor", "LatencyStats", "replay", "StreamResult",
           "monitor_source"]
