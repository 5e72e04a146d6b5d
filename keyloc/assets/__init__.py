"""Files bundled with keyloc: the default object (made by scripts/make_default_object.py, CC0) and the default
camera (640x480, RealSense-class K), used by `keyloc demo` and as defaults elsewhere."""

from __future__ import annotations

from pathlib import Path

ASSETS_DIR = Path(__file__).resolve().parent


def default_object_path() -> Path:
    """The bundled default object's OBJ (metres; its .mtl and .png texture lie beside it)."""
    return ASSETS_DIR / "default_object" / "default_object.obj"


def default_camera_path() -> Path:
    """The bundled default camera (keyloc camera JSON, read by keyloc.camera.load_camera)."""
    return ASSETS_DIR / "default_camera.json"
