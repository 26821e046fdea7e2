"""Import Ultralytics fully offline: no downloads, no auto-install, no telemetry, a local font.

Ultralytics fetches ``Arial.ttf`` for plots (``check_font``, called even by
``check_det_dataset``), may ``pip install`` missing packages (``YOLO_AUTOINSTALL``), checks
AMP with a downloaded ``yolo11n.pt`` (avoided by ``amp=False`` in :mod:`flope.detect.train`)
and syncs settings/analytics. :func:`ultralytics_offline` sets ``YOLO_OFFLINE=1``,
``YOLO_AUTOINSTALL=false``, a writable ``YOLO_CONFIG_DIR`` (``$FLOPE_CACHE/ultralytics``)
*before* the first import, turns settings sync off, and copies matplotlib's DejaVuSans.ttf
into the config dir as ``Arial.ttf`` / ``Arial.Unicode.ttf``.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

from ._util import flope_cache_dir

_FONT_NAMES = ("Arial.ttf", "Arial.Unicode.ttf")


def _local_ttf() -> Path | None:
    try:
        import matplotlib
    except ImportError:
        return None
    p = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
    return p if p.exists() else None


def _install_fonts(config_dir: Path) -> None:
    src = _local_ttf()
    if src is None:
        return
    config_dir.mkdir(parents=True, exist_ok=True)
    for name in _FONT_NAMES:
        dst = config_dir / name
        if not dst.exists():
            shutil.copyfile(src, dst)


def ultralytics_offline():
    """Return the ``ultralytics`` module, imported (or patched, if already imported) for offline use."""
    if "ultralytics" not in sys.modules:
        os.environ.setdefault("YOLO_CONFIG_DIR", str(flope_cache_dir() / "ultralytics"))
        os.environ["YOLO_OFFLINE"] = "1"
        os.environ["YOLO_AUTOINSTALL"] = "false"
        os.environ.setdefault("YOLO_VERBOSE", "false")
        Path(os.environ["YOLO_CONFIG_DIR"]).mkdir(parents=True, exist_ok=True)
    import ultralytics
    from ultralytics import utils as uutils
    from ultralytics.utils import checks

    for mod in (uutils, checks):  # names imported at module level in both
        if hasattr(mod, "AUTOINSTALL"):
            mod.AUTOINSTALL = False
        if hasattr(mod, "ONLINE"):
            mod.ONLINE = False
    try:
        uutils.SETTINGS.update({"sync": False})
    except (KeyError, TypeError, OSError):  # settings schema of another version / read-only config
        pass
    for d in {Path(uutils.USER_CONFIG_DIR), Path(getattr(checks, "USER_CONFIG_DIR", uutils.USER_CONFIG_DIR))}:
        _install_fonts(d)
    return ultralytics
