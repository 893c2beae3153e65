"""The drive model a method bench designs from: commissioned over the link as ``hil run`` does, or the oracle.

``commission`` (the default) is the product's path: the same :meth:`~hil.runtime.service.Service.commission`
an operator runs, over the bench's own link to the drive process, then the auto-design of
:func:`hil.algorithms.registry.build`. ``truth`` is :func:`hil.bench.truth.truth_model`, what a
perfect commissioning would have measured: the oracle a bench compares the product with.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

from hil.algorithms.commissioning import BaselineCapture, CommissioningError
from hil.model.drive_model import DriveModelFile

#: where a method bench's drive model comes from
MODEL_SOURCES = ("commission", "truth")
#: a method designed from the commissioned model ends within this of the oracle's (the issue's 3 %)
ORACLE_TOLERANCE = 1.03


def oracle_comparison(ours: float, oracle: float) -> dict[str, Any]:
    """``final_over_oracle`` and ``within_3pct_of_oracle`` of a figure where lower is better."""
    ratio = ours / oracle
    return {"final_over_oracle": round(ratio, 4), "within_3pct_of_oracle": bool(ratio <= ORACLE_TOLERANCE)}


def commission_over(url: str, params: dict[str, Any] | None = None,
                    progress: Callable[[str], None] | None = None) -> tuple[DriveModelFile | None, str | None, dict]:
    """Commission the drive at ``url`` through a :class:`~hil.runtime.service.Service`.

    Returns the model (None if refused), the refusal, and what was seen: the plan (``plan``), its
    baseline capture (``baseline``), the stages' progress (``stages``), the service's per-revolution
    history while commissioning (``history``) and its link faults' alarms (``link_faults``).
    """
    from hil.runtime.service import running_service

    t0 = time.perf_counter()
    seen: dict[str, Any] = {"baseline": None, "plan": None, "stages": [], "history": []}
    with running_service(url) as svc:
        def on_stage(p: dict) -> None:
            plan = svc.commissioning
            if plan is not None:
                seen["plan"] = plan  # kept: the service drops a plan that stopped
                if isinstance(plan.step, BaselineCapture):
                    seen["baseline"] = plan.step
            seen["stages"].append({k: p[k] for k in ("stage", "seconds", "pes_3sigma_max_pct")})
            if progress is not None:
                progress(f"{p['stage']} at {p['seconds']} s of drive time (worst budget window "
                         f"{p['pes_3sigma_max_pct']} %, wall {time.perf_counter() - t0:.1f} s)")

        try:
            model, error = svc.commission(dict(params or {}), progress=on_stage), None
        except CommissioningError as exc:
            model, error = None, str(exc)
        seen["history"] = [h for h in svc.history if h.get("state") == "commissioning"]
        seen["link_faults"] = [f["alarm"] for f in svc.faults]
    return model, error, seen


def bench_model(source: str, url: str, preset: str, seed: int = 1, plant_index: int = 0,
                tag: str = "bench") -> DriveModelFile:
    """The model a method bench designs from (module doc); :class:`CommissioningError` if refused."""
    if source == "truth":
        from .truth import truth_model

        return truth_model(preset, plant_index=plant_index, seed=seed)
    if source != "commission":
        raise ValueError(f"model source {source!r}: one of {', '.join(MODEL_SOURCES)}")
    model, error, _ = commission_over(url, progress=lambda m: print(f"[{tag}] commissioning: {m}", file=sys.stderr,
                                                                    flush=True))
    if model is None:
        raise CommissioningError(error)
    return model
