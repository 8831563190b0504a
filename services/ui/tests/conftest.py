"""Fixtures of the console's tests; makes ``telepick.ui`` importable before the wheel lists it."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

UI = Path(__file__).resolve().parents[1]


def _register_ui_package() -> None:
    """Map ``services/ui`` to ``telepick.ui`` when the installed distribution does not yet."""
    if importlib.util.find_spec("telepick.ui") is not None:
        return
    import telepick

    spec = importlib.util.spec_from_file_location(
        "telepick.ui", UI / "__init__.py", submodule_search_locations=[str(UI)]
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["telepick.ui"] = module
    spec.loader.exec_module(module)
    telepick.ui = module  # type: ignore[attr-defined]


_register_ui_package()
