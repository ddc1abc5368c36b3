"""Let SAPIEN / ManiSkill 3 simulate on a machine without any Vulkan render device.

SAPIEN creates its render device lazily, the first time a render object is built. ManiSkill builds
`sapien.render.RenderMaterial` objects (visual materials for the table, peg, charger, robot URDF ...)
even with ``render_backend="none"``; on a machine without a Vulkan device that supports
``VK_KHR_external_semaphore_fd`` (e.g. Debian 12's lavapipe), the constructor raises
``RuntimeError: failed to find a rendering device`` and no env can be built.

`ensure_render_fallback()` probes for a device once. Only when none exists, it replaces the names
``RenderMaterial`` and ``RenderTexture2D`` by inert attribute holders (`_InertRenderObject`) in
``sapien.pysapien.render``, ``sapien.render`` and every already-imported module that holds its own
reference to the original class (``sapien.wrapper.urdf_loader``, ``sapien.wrapper.renderer``,
``mani_skill.utils.building._mjcf_loader`` ...). Physics and state observations are unaffected;
any camera / image observation or rendering is unavailable (use ``obs_mode="state"``).

It is idempotent and never patches anything when a device exists. Call it before importing
``mani_skill`` / before ``gym.make``; calling it later still works because of the module scan.
"""

from __future__ import annotations

import logging
import sys
import threading
from typing import Any

log = logging.getLogger(__name__)

_LOCK = threading.Lock()
_STATE: dict[str, Any] = {"probed": False, "applied": False, "originals": {}}

_PATCHED_NAMES = ("RenderMaterial", "RenderTexture2D")


class _InertRenderObject:
    """Stand-in for a SAPIEN render object: stores constructor args / attributes, renders nothing.

    Any ``set_xxx(value)`` call stores ``xxx``; any ``get_xxx()`` returns what was stored (or None),
    so material code such as ``mat.set_base_color(...)`` or ``mat.diffuse_texture = tex`` works.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        object.__setattr__(self, "_args", args)
        for key, value in kwargs.items():
            object.__setattr__(self, key, value)

    def __getattr__(self, name: str) -> Any:  # only called when normal lookup fails
        if name.startswith("__") and name.endswith("__"):
            raise AttributeError(name)
        if name.startswith("set_"):
            attr = name[4:]

            def _setter(value: Any = None, *args: Any, **kwargs: Any) -> None:
                object.__setattr__(self, attr, value)

            return _setter
        if name.startswith("get_"):
            attr = name[4:]
            return lambda *args, **kwargs: self.__dict__.get(attr)
        return None

    def __repr__(self) -> str:
        return f"<{type(self).__name__} (no render device)>"


class InertRenderMaterial(_InertRenderObject):
    """Replacement for `sapien.render.RenderMaterial` on machines without a render device."""


class InertRenderTexture2D(_InertRenderObject):
    """Replacement for `sapien.render.RenderTexture2D` on machines without a render device."""


_REPLACEMENTS = {"RenderMaterial": InertRenderMaterial, "RenderTexture2D": InertRenderTexture2D}


def _has_render_device() -> bool:
    """The cheapest probe: building one material forces SAPIEN to pick a render device."""
    import sapien

    try:
        sapien.render.RenderMaterial()
    except RuntimeError as err:
        if "rendering device" in str(err) or "render device" in str(err):
            return False
        raise
    return True


def _patch_modules() -> int:
    """Replace every module-level reference to the original classes; returns how many were replaced."""
    originals = _STATE["originals"]
    count = 0
    for mod_name, module in list(sys.modules.items()):
        if module is None:
            continue
        mdict = getattr(module, "__dict__", None)
        if not isinstance(mdict, dict):
            continue
        for name, original in originals.items():
            if mdict.get(name) is original:
                try:
                    setattr(module, name, _REPLACEMENTS[name])
                    count += 1
                except (AttributeError, TypeError):  # read-only module; ignore
                    pass
    return count


def ensure_render_fallback() -> bool:
    """Install the no-render-device fallback if (and only if) SAPIEN has no render device.

    Returns True when the fallback is (or was already) applied, False when a device exists.
    """
    with _LOCK:
        if _STATE["probed"]:
            if _STATE["applied"]:
                _patch_modules()  # modules imported since the first call may hold originals
            return _STATE["applied"]
        import sapien
        import sapien.pysapien.render as pyrender

        _STATE["probed"] = True
        if _has_render_device():
            return False
        for name in _PATCHED_NAMES:
            original = getattr(pyrender, name, None)
            if original is not None:
                _STATE["originals"][name] = original
        _patch_modules()
        for name in _PATCHED_NAMES:  # make sure the two canonical places are patched
            for module in (pyrender, sapien.render):
                setattr(module, name, _REPLACEMENTS[name])
        _STATE["applied"] = True
        log.info("no render device: SAPIEN rendering disabled, state observations only")
        return True


def render_fallback_applied() -> bool:
    """Whether `ensure_render_fallback` has replaced the render classes in this process."""
    return bool(_STATE["applied"])
