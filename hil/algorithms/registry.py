"""Methods by name, built from a command's parameters (``{"method": "ilc", "gamma": 0.8}``)."""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from hil.core import DriveInfo, ParameterError

from .base import Compensator

#: method name -> (module, class); imported when first used
CLASSES = {"ilc": ("hil.algorithms.ilc", "IlcCompensator"), "mfxlms": ("hil.algorithms.mfxlms", "MfxLmsCompensator"),
           "arc": ("hil.algorithms.arc", "ArcCompensator")}
#: constructor arguments taken from the drive's stated model when a command leaves them out
MODEL_ARGUMENTS = ("plant", "model")
#: short names operators use, mapped to constructor arguments
ALIASES = {"gamma": "step_size", "m": "revolutions"}


def methods() -> tuple[str, ...]:
    return tuple(CLASSES)


def drive_model(info: DriveInfo, preset: str | None = None):
    """The drive's model from its preset: the one it names in DRIVE_INFO, or a user's preset file."""
    from firmware_sim.model import DriveModel
    from firmware_sim.preset import PresetError, load_preset

    try:
        return DriveModel.from_preset(load_preset(preset or info.preset))
    except PresetError as exc:
        raise ParameterError("preset", preset or info.preset, f"a known preset or a .toml file ({exc})") from exc


def compensator_class(method: str) -> type[Compensator]:
    if method not in CLASSES:
        raise ParameterError("method", method, " | ".join(CLASSES))
    module, name = CLASSES[method]
    return getattr(importlib.import_module(module), name)


def build(method: str, info: DriveInfo, lookahead: int, params: dict[str, Any]) -> Compensator:
    """A compensator for ``method``; unknown methods or parameters raise :class:`ParameterError`."""
    cls = compensator_class(method)
    allowed = [p for p in inspect.signature(cls).parameters if p not in ("info", "lookahead")]
    kwargs = {}
    given = {}
    for key, value in params.items():
        name = ALIASES.get(key, key)
        if name not in allowed and name != "preset":
            raise ParameterError(key, value, "one of " + ", ".join(sorted(allowed + ["preset"])))
        kwargs[name] = value
        given[name] = key
    preset = kwargs.pop("preset", None) if "preset" not in allowed else None
    for name in MODEL_ARGUMENTS:
        if name in allowed and name not in kwargs:
            kwargs[name] = drive_model(info, preset)
    try:
        return cls(info, lookahead, **kwargs)
    except ParameterError as exc:  # name the field as the operator spelled it
        raise ParameterError(given.get(exc.field, exc.field), exc.value, exc.allowed) from exc
    except TypeError as exc:
        raise ParameterError("params", params, f"valid arguments of {method} ({exc})") from exc
