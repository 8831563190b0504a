"""Headless Chromium for the console's tests and benchmark: Debian's build, driven by Playwright.

No browser is downloaded: Playwright gets ``executable_path`` (``$TELEPICK_CHROMIUM`` or
``/usr/bin/chromium``, from Debian's ``chromium`` package). WebGL runs on SwiftShader (the CPU),
as it would on a machine without a GPU.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

__all__ = ["CHROMIUM_ARGS", "chromium_path", "launch"]

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def chromium_path() -> Path | None:
    """The Chromium binary to drive, or None if there is none."""
    configured = os.environ.get("TELEPICK_CHROMIUM", "").strip()
    for candidate in (configured, "/usr/bin/chromium", shutil.which("chromium") or ""):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    return None


async def launch(playwright: Any) -> Any:
    """A headless Chromium browser (async Playwright); RuntimeError if Chromium is missing."""
    path = chromium_path()
    if path is None:
        raise RuntimeError("no Chromium: apt-get install chromium (or set TELEPICK_CHROMIUM)")
    return await playwright.chromium.launch(executable_path=str(path), args=CHROMIUM_ARGS, headless=True)
