"""Optional dependencies (the package's extras): import them or say which extra to install.

``pip install "rimeo_ppl[sim]"`` (pybullet: the PyBullet simulators), ``[gym]``
(gymnasium: :mod:`rimeo_ppl.interop` and the gym environments), ``[arviz]``
(:meth:`rimeo_ppl.inference.mcmc.MCMCResult.to_arviz`), ``[peers]`` (seals / imitation
converters and cross-checks), ``[ray]`` (``--executor ray``).
"""

from __future__ import annotations

import importlib
from types import ModuleType

from .errors import RimeoError

__all__ = ["MissingExtraError", "require"]


class MissingExtraError(RimeoError, ImportError):
    """An optional dependency is not installed; the message names the extra to install."""


def require(module: str, extra: str, purpose: str) -> ModuleType:
    """Import ``module`` or raise :class:`MissingExtraError` naming ``rimeo_ppl[extra]``."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtraError(
            f"{purpose} needs the optional dependency {module!r}, which is not installed: "
            f"pip install \"rimeo_ppl[{extra}]\"", name=module) from exc
