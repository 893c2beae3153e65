"""Methods by name, built from a command's parameters (``{"method": "ilc", "gamma": 0.8}``) and the drive model."""

from __future__ import annotations

import importlib
import inspect
from typing import TYPE_CHECKING, Any

from hil.core import DriveInfo, ParameterError

from .base import Compensator

if TYPE_CHECKING:
    from hil.model.drive_model import DriveModelFile

#: method name -> (module, class); imported when first used
CLASSES = {"ilc": ("hil.algorithms.ilc", "IlcCompensator"), "mfxlms": ("hil.algorithms.mfxlms", "MfxLmsCompensator"),
           "arc": ("hil.algorithms.arc", "ArcCompensator")}
#: methods that cannot run without a commissioned drive model (ILC measures S itself when it has none)
NEEDS_MODEL = ("mfxlms", "arc")
#: short names operators use, mapped to constructor arguments
ALIASES = {"gamma": "step_size", "m": "revolutions"}
#: design options that are not constructor arguments
DESIGN_OPTIONS = {"arc": ("periods_hz",)}


def methods() -> tuple[str, ...]:
    return tuple(CLASSES)


def compensator_class(method: str) -> type[Compensator]:
    if method not in CLASSES:
        raise ParameterError("method", method, " | ".join(CLASSES))
    module, name = CLASSES[method]
    return getattr(importlib.import_module(module), name)


def build(method: str, info: DriveInfo, lookahead: int, params: dict[str, Any],
          model: DriveModelFile | None = None) -> Compensator:
    """A compensator for ``method``, designed from ``model`` (:mod:`.design`) with ``params`` overriding.

    Unknown methods or parameters, a missing model, or a design the compensator refuses (e.g. ARC's
    below its margin floor) raise :class:`ParameterError`.
    """
    from .design import DESIGNS, FALLBACKS

    cls = compensator_class(method)
    allowed = [p for p in inspect.signature(cls).parameters if p not in ("info", "lookahead")]
    options = DESIGN_OPTIONS.get(method, ())
    kwargs, given, design_opts = {}, {}, {}
    for key, value in params.items():
        name = ALIASES.get(key, key)
        if name in options:
            design_opts[name] = value
            continue
        if name not in allowed:
            raise ParameterError(key, value, "one of " + ", ".join(sorted(allowed + list(options))))
        kwargs[name] = value
        given[name] = key
    if model is None and method in NEEDS_MODEL:
        raise ParameterError("model", None, f"a commissioned drive model for {method}: run `commission` first, "
                             "or give one (hil run --model FILE)")
    try:
        if model is None:
            defaults = {}
        else:  # the operator's values of the design function's own arguments (e.g. the ILC's M) shape it too
            design = DESIGNS[method]
            own = [p for p in inspect.signature(design).parameters if p not in ("model", "info", "lookahead")]
            shared = {k: v for k, v in kwargs.items() if k in own}
            defaults = design(model, info, lookahead, **design_opts, **shared)
        fallback, ruled_out = FALLBACKS.get(method, (None, ()))
        first: ParameterError | None = None
        while True:
            try:
                return cls(info, lookahead, **{**defaults, **kwargs})
            except ParameterError as exc:
                first = first or exc
                retry = None if fallback is None or set(given) & set(ruled_out) or design_opts else \
                    fallback(defaults, exc)
                if retry is None and exc is not first:  # the last design's reason, and why the first was not
                    raise ParameterError(exc.field, exc.value, f"{exc.allowed} (designed again after "
                                         f"{first.field}={first.value!r}: {first.allowed})") from first
                if retry is None:
                    raise
                defaults = retry
    except ParameterError as exc:  # name the field as the operator spelled it
        raise ParameterError(given.get(exc.field, exc.field), exc.value, exc.allowed) from exc
    except TypeError as exc:
        raise ParameterError("params", params, f"valid arguments of {method} ({exc})") from exc
