"""The capture service: frames from the configured source onto the bus.

| key | model | direction | rate |
|---|---|---|---|
| ``capture/rgbd/<camera>`` | RGBDFrame | out | ``fps`` (30 Hz) |
| ``robot/state`` | JointState | in (``sim`` source) | robot rate |
| ``sim/world`` | World | in (``sim`` source) | 10 Hz + changes |
"""

from __future__ import annotations

import logging

from telepick import keys
from telepick.bus import Bus

from .config import CaptureSettings
from .source import FrameSource, create_source

__all__ = ["Settings", "run"]

Settings = CaptureSettings

log = logging.getLogger("telepick.capture")


async def run(settings: Settings, bus: Bus, *, source: FrameSource | None = None) -> None:
    """Publish frames until cancelled or the source ends (``source`` replaces the configured one)."""
    source = source or create_source(settings, bus)
    key = keys.capture_rgbd(settings.bus.cell, keys.validate(settings.camera, "camera"))
    log.info("capture up: %s source on %s at %.0f fps", settings.source, key, settings.fps)
    published = 0
    try:
        async for frame in source.frames():
            bus.publish(key, frame)
            published += 1
    finally:
        source.close()
        log.info("capture down after %d frames", published)
