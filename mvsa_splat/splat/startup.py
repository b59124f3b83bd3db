"""A faster start for every nerfstudio command: one stack frame instead of ``inspect.stack()``.

``nerfstudio.configs.method_configs`` (imported by ns-train, ns-viewer, ns-export, ns-render,
ns-eval) builds one placeholder config per not-installed external method (26 in 1.1.5), and each
placeholder's ``__post_init__`` calls ``inspect.stack()`` only to see whether its caller's caller is
``get_external_methods``. ``inspect.stack()`` reads the source of every frame and scans
``sys.modules`` for each (thousands of modules once torch and open3d are loaded): 26 calls took
12-25 s of every command's start on a loaded 2-core machine (measured: the method_configs import
15.2 s before, 2.8 s after, side by side at load ~9).

The plugin's entry point is imported while nerfstudio discovers plugins, just before it builds those
placeholders, so it can replace that check with ``sys._getframe(2)`` — the same frame, the same
decision; a placeholder built anywhere else (``ns-train <external method>``) still runs nerfstudio's
own ``__post_init__``, which offers to install the method. Nothing is changed if the check is not
the one this was written against.
"""

from __future__ import annotations

import sys


def speed_up_external_method_placeholders() -> bool:
    """Install the one-frame check (see the module docstring); True when it is in place."""
    try:
        from nerfstudio.configs import external_methods
    except ImportError:
        return False
    placeholder = external_methods.ExternalMethodDummyTrainerConfig
    original = placeholder.__post_init__
    if getattr(original, "_mvsa_one_frame", False):
        return True
    if "stack" not in original.__code__.co_names:  # another nerfstudio: leave it alone
        return False

    def __post_init__(self) -> None:
        # frames: 0 this, 1 the dataclass __init__, 2 whoever built the placeholder
        if sys._getframe(2).f_code.co_name == "get_external_methods":
            return
        original(self)

    __post_init__._mvsa_one_frame = True  # type: ignore[attr-defined]
    placeholder.__post_init__ = __post_init__
    return True


__all__ = ["speed_up_external_method_placeholders"]
