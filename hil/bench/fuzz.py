"""Property-based checks of what arrives from outside: frames, commands, service requests, presets.

One hypothesis strategy and one check per input. ``tests/test_fuzz.py`` runs them
at a small count, ``hil bench faults --fuzz N`` (:func:`run_fuzz`) at ``N``
examples each. The property is the same everywhere: any input gives a result or
the module's own error with a clear message (naming the field), never another
exception, and a refused service request changes nothing.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import time
import tomllib
from typing import Any

import numpy as np

from firmware_sim.drive import drive_info
from firmware_sim.preset import PRESET_DIR, Preset, PresetError, load_preset, parse_preset
from hil.commands.protocol import VERBS, Command, CommandError, parse_command
from hil.core import Channel
from hil.protocol import codec

from . import progress


def _hypothesis() -> Any:
    """The hypothesis package, imported when a strategy or property is first built: a test library, in the
    [test] extra, not a dependency of the product (the checks here need none of it)."""
    try:
        import hypothesis as h
        import hypothesis.strategies  # noqa: F401 - h.strategies
    except ModuleNotFoundError as exc:
        raise ModuleNotFoundError(f"the fuzz properties need hypothesis ({exc}): pip install -e '.[test]' "
                                  "(or pip install hypothesis)", name="hypothesis") from exc
    return h


# ---- frames -----------------------------------------------------------------------------------------
_INFO = drive_info(load_preset("graham2006"))
_VALID = [codec.encode(f, fd=fd) for f, fd in (
    (codec.PesBatch(3, [1, -2, 2047, -2047, 0]), False),
    (codec.PesBatch(15, list(range(-20, 20))), True),
    (codec.InjectionBatch(Channel.DAC, 7, [5, 4, 3, 2, 1]), False),
    (codec.InjectionBatch(Channel.REF, 0, [0] * 40), True),
    (codec.Engage(codec.Command.ENGAGE, Channel.REF, 120, 0), False),
    (codec.EngageAck(codec.EngageResult.OK, Channel.DAC, 120, 240), False),
    (codec.DriveSync(1200, 10), False),
    (codec.DriveStatus(codec.DriveState.ENGAGED, codec.StatusFlags.LATE, 1, 2, 3), False),
    (codec.Heartbeat(1, 2, 3, 4, 5), False),
    (codec.InfoRequest(), False),
)] + [codec.encode(p) for p in codec.info_pages(_INFO, 5)]
_FRAME_TYPES = (codec.PesBatch, codec.InjectionBatch, codec.Engage, codec.EngageAck, codec.DriveSync,
                codec.DriveStatus, codec.Heartbeat, codec.InfoRequest, codec.DriveInfoPage)
_CLASSIC_BATCH = {codec.layout(False)[1], *codec.layout(False)[2].values()}


def _mutated_frame(draw) -> tuple[int, bytes]:
    st = _hypothesis().strategies
    arb, data = draw(st.sampled_from(_VALID))
    raw = bytearray(data)
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.sampled_from(("flip", "cut", "grow", "id")))
        if op == "flip" and raw:
            i = draw(st.integers(0, len(raw) - 1))
            raw[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "cut" and raw:
            del raw[draw(st.integers(0, len(raw) - 1)):]
        elif op == "grow":
            raw += draw(st.binary(min_size=1, max_size=8))
        elif op == "id":
            arb = draw(st.sampled_from([arb ^ 1, arb + 1, arb - 1, 0x7FF, 0]))
    return arb, bytes(raw)


def frames() -> Any:
    """``(arbitration_id, payload)``: valid frames mutated, arbitrary bytes, and values of the wrong type."""
    st = _hypothesis().strategies
    odd = st.one_of(st.none(), st.text(max_size=8), st.floats(), st.lists(st.integers(0, 255), max_size=8))
    return st.one_of(st.composite(_mutated_frame)(),
                     st.tuples(st.integers(-1, 0x900), st.binary(max_size=72)),
                     st.tuples(st.one_of(st.integers(), odd), st.one_of(st.binary(max_size=72), odd)))


def check_decode(arb: Any, data: Any) -> None:
    """``codec.decode`` returns a protocol frame or raises :class:`~hil.protocol.codec.FrameError` only."""
    try:
        frame = codec.decode(arb, data)
    except codec.FrameError as exc:
        assert exc.reason in ("unknown_id", "length", "value") and str(exc), exc
        return
    assert isinstance(frame, _FRAME_TYPES), frame
    if arb in _CLASSIC_BATCH:  # every bit is a field: the frame encodes back to the same bytes
        assert codec.encode(frame) == (arb, bytes(data))


# ---- commands ---------------------------------------------------------------------------------------
_PARAM_NAMES = ("method", "gamma", "m", "step_size", "revolutions", "settle", "target_3sigma", "restart_3sigma",
                "harmonics", "bandwidth_hz", "min_magnitude", "excitation_amplitude", "averaging", "restore",
                "name", "response", "identification_revolutions")
_METHODS = ("ilc", "mfxlms", "arc", "zero", "")


def _json() -> Any:
    st = _hypothesis().strategies
    return st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12),
                        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                                    max_size=4), max_leaves=12)


def _params() -> Any:
    st = _hypothesis().strategies
    value = st.one_of(_json(), st.sampled_from(_METHODS), st.floats(-3, 3), st.integers(-3, 200))
    return st.dictionaries(st.one_of(st.sampled_from(_PARAM_NAMES), st.text(max_size=8)), value, max_size=5)


def commands() -> Any:
    """``(verb, payload)`` as a command queryable receives them."""
    st = _hypothesis().strategies
    verbs = st.one_of(st.sampled_from(VERBS), st.text(max_size=10))
    payloads = st.one_of(st.none(), st.binary(max_size=64), st.text(max_size=64),
                         _params().map(lambda p: json.dumps(p).encode()),
                         st.integers(1, 5000).map(lambda d: "[" * d + "]" * d))  # deep nesting
    return st.tuples(verbs, payloads)


def check_parse_command(verb: Any, payload: Any) -> None:
    """``parse_command`` returns a valid command or raises :class:`CommandError` naming the field."""
    try:
        cmd = parse_command(verb, payload)
    except CommandError as exc:
        assert isinstance(exc.field, str) and all(isinstance(x, str) and x for x in (exc.allowed, exc.message)), exc
        return
    assert isinstance(cmd, Command) and cmd.verb in VERBS and isinstance(cmd.params, dict)


def requests() -> Any:
    """``(verb, params)`` handed to :meth:`Service.request`, valid or not."""
    st = _hypothesis().strategies
    verbs = st.one_of(st.sampled_from(VERBS), st.sampled_from(("jump", "__init__", "", "START")))
    return st.tuples(verbs, st.one_of(_params(), st.none(), _json()))


def _service_state(svc) -> tuple:
    comp = svc.loop.compensator
    t = svc.transition
    return (svc.state, svc.status.method, json.dumps(svc.status.params, sort_keys=True, default=repr),
            svc.status.alarm, None if t is None else (id(t.compensator), t.state, t.method), id(comp),
            None if comp is None else comp.frozen, svc.loop.ramp.target, id(svc.guard))


def check_request(svc, verb: Any, params: Any) -> dict:
    """``Service.request`` never raises, always answers ``ok``/``state``; a refusal changes nothing."""
    before = _service_state(svc)
    reply = svc.request(verb, params)
    assert isinstance(reply, dict) and isinstance(reply.get("ok"), bool) and reply.get("state") == svc.state
    json.dumps(reply, default=repr)
    if not reply["ok"]:
        err = reply["error"]
        assert isinstance(err["field"], str) and all(isinstance(err[k], str) and err[k]
                                                     for k in ("allowed", "message")), err
        assert _service_state(svc) == before, (verb, params, reply)
    return reply


# ---- presets ----------------------------------------------------------------------------------------
_TABLES = [json.dumps(tomllib.loads(p.read_text())) for p in sorted(PRESET_DIR.glob("*.toml"))]
_FIELD = re.compile(r"^(unknown preset|[A-Za-z_][\w.\[\]]*\s*[:=])")


def _toml() -> Any:
    st = _hypothesis().strategies
    return st.recursive(st.booleans() | st.integers(-10**12, 10**12) | st.floats() | st.text(max_size=8),
                        lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner,
                                                                                    max_size=3), max_leaves=8)


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, prefix + (i,))
    return out


def presets() -> Any:
    """A shipped preset's table with 1-4 mutations: a value replaced, a key deleted or added."""
    return _hypothesis().strategies.composite(_mutated_preset)()


def _mutated_preset(draw) -> dict:
    st = _hypothesis().strategies
    table = json.loads(draw(st.sampled_from(_TABLES)))  # a fresh copy
    for _ in range(draw(st.integers(1, 4))):
        path = draw(st.sampled_from(_paths(table)))
        op = draw(st.sampled_from(("replace", "delete", "add")))
        if not path:
            continue
        parent = table
        for key in path[:-1]:
            parent = parent[key]
        if op == "replace":
            parent[path[-1]] = draw(st.one_of(_toml(), st.floats(allow_nan=True, allow_infinity=True)))
        elif op == "delete":
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.text(max_size=8))] = draw(_toml())
    return table


def check_preset(table: dict) -> None:
    """``parse_preset`` returns a preset with finite numbers or raises :class:`PresetError` naming the field."""
    try:
        preset = parse_preset(table)
    except PresetError as exc:
        assert _FIELD.match(str(exc)), str(exc)
        return
    assert isinstance(preset, Preset)
    bad = [(path, v) for path, v in _numbers(preset, "preset") if not math.isfinite(v)]
    assert not bad, bad  # every number, down to each mode, notch, periodic line and RRO table entry


def _numbers(obj: Any, path: str):
    """``(path, value)`` of every number inside a preset: dataclass fields, sequences, dicts, arrays."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return
    if isinstance(obj, (int, float, np.integer, np.floating)):
        yield path, float(obj)
    elif isinstance(obj, complex):
        yield from ((f"{path}.real", obj.real), (f"{path}.imag", obj.imag))
    elif isinstance(obj, np.ndarray):
        yield from ((f"{path}{list(i)}", float(v)) for i, v in np.ndenumerate(np.abs(obj)))
    elif dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            yield from _numbers(getattr(obj, f.name), f"{path}.{f.name}")
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _numbers(v, f"{path}[{k!r}]")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _numbers(v, f"{path}[{i}]")


# ---- runners ----------------------------------------------------------------------------------------
def property_of(check, strategy: Any, examples: int):
    """A hypothesis test running ``check(*args)`` on ``examples`` draws of ``strategy`` (tuples)."""
    h = _hypothesis()

    @h.settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(h.HealthCheck))
    @h.given(strategy)
    def prop(args):
        check(*args)

    return prop


def run_fuzz(examples: int, service=None) -> dict:
    """Run every property with ``examples`` examples (the request one only with a ``service``).

    Returns ``{target: {"examples": n, "failures": 0 | 1, "error": first failure}}``.
    """
    targets = [("decode", frames(), check_decode), ("parse_command", commands(), check_parse_command),
               ("preset", presets().map(lambda t: (t,)), check_preset)]
    if service is not None:
        targets.append(("request", requests(), lambda v, p: check_request(service, v, p)))
    out = {}
    for name, strategy, check in targets:
        ran = [0]
        t0 = time.perf_counter()

        def counted(*args, check=check, ran=ran, name=name, t0=t0):
            ran[0] += 1
            if ran[0] % 10000 == 0:
                _progress(f"fuzz {name}: {ran[0]} examples, {time.perf_counter() - t0:.0f} s")
            check(*args)

        try:
            property_of(counted, strategy, examples)()
            out[name] = {"examples": ran[0], "failures": 0}
        except Exception as exc:  # noqa: BLE001 - a failing property is a result of the bench
            out[name] = {"examples": ran[0], "failures": 1, "error": f"{type(exc).__name__}: {exc}"[:1000]}
        out[name]["seconds"] = round(time.perf_counter() - t0, 1)
    return out


_progress = progress("faults")
