"""Bad input, property-based (hypothesis): frame decoder, command parser, service requests, preset loader.

The strategies and checks are ``hil.bench.fuzz``'s; here 2000 examples of frames and commands, 1000 of
presets and of service requests (the costlier ones; ``hil bench faults --fuzz 100000`` runs 10^5 each).
"""

import math

import pytest

from firmware_sim.preset import PresetError, parse_preset
from hil.bench import faults, fuzz
from hil.bench.harness import drive_process
from hil.commands.protocol import CommandError, parse_command
from hil.runtime.persistence import StateStore

EXAMPLES = 2000
SLOW_EXAMPLES = 1000


def test_decoder_returns_a_frame_or_raises_frame_error_only():
    fuzz.property_of(fuzz.check_decode, fuzz.frames(), EXAMPLES)()


def test_command_parser_returns_a_command_or_names_the_field():
    fuzz.property_of(fuzz.check_parse_command, fuzz.commands(), EXAMPLES)()


def test_command_parser_refuses_deeply_nested_json():
    # found by the fuzzer: json.loads raised RecursionError (not a ValueError) past ~1000 levels
    with pytest.raises(CommandError) as info:
        parse_command("start", "[" * 20000 + "]" * 20000)
    assert info.value.field == "payload"


def test_preset_loader_accepts_finite_presets_or_names_the_field():
    fuzz.property_of(fuzz.check_preset, fuzz.presets().map(lambda t: (t,)), SLOW_EXAMPLES)()


@pytest.mark.parametrize("mutate, field", [
    # found by the fuzzer: sections of the wrong type crashed (TypeError / AttributeError), NaN passed the ranges
    (lambda t: t.update(drive=[1, 2]), "drive"),
    (lambda t: t["plant"].update(modes={"freq_hz": 1.0}), "plant.modes"),
    (lambda t: t["disturbances"].update(rro=True), "disturbances.rro"),
    (lambda t: t["drive"].update(rpm=math.nan), "drive.rpm"),
    (lambda t: t["converters"].update(dac_full_scale=math.inf), "converters.dac_full_scale"),
])
def test_preset_loader_names_the_bad_field(mutate, field):
    import json

    table = json.loads(fuzz._TABLES[0])
    mutate(table)
    with pytest.raises(PresetError, match=f"^{field.replace('.', '[.]')}"):
        parse_preset(table)


@pytest.mark.parametrize("where", ["modes", "notches", "periodic", "rro"])
def test_check_preset_finds_a_nan_anywhere_in_a_parsed_preset(monkeypatch, where):
    # the check must not pass what a parser let through: a NaN deep in a mode, notch, periodic line or
    # RRO table (not only the preset's top-level numbers) fails it, naming where
    import dataclasses
    import json

    good = next(p for p in map(parse_preset, map(json.loads, fuzz._TABLES)) if getattr(p, where))
    inner = getattr(good, where)
    first = inner[0] if isinstance(inner, tuple) else inner
    name = next(f.name for f in dataclasses.fields(first) if isinstance(getattr(first, f.name), float))
    bad_first = dataclasses.replace(first, **{name: math.nan})
    bad = dataclasses.replace(good, **{where: (bad_first, *inner[1:]) if isinstance(inner, tuple) else bad_first})
    monkeypatch.setattr(fuzz, "parse_preset", lambda table: bad)
    with pytest.raises(AssertionError, match=f"preset.{where}"):
        fuzz.check_preset({})


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with drive_process(faults.PRESET, seed=faults.SEED, extra=faults.DRIVE_EXTRA) as (_, url), \
            faults.running_service(url, store=StateStore(tmp_path_factory.mktemp("state"))) as svc:
        svc.run(seconds=10, until=lambda s: len(s.history) >= 3)
        yield svc


@pytest.mark.parametrize("state", ["idle", "learning"])
@pytest.mark.slow
def test_service_request_always_answers_and_a_refusal_changes_nothing(service, state):
    if state == "learning":
        comp = faults.learning_ilc(service)
        service.start(comp, "ilc")
        service.run(seconds=20, until=lambda s: s.state == "learning" and comp.iteration >= 1)
        assert service.state == "learning"
    replies = []
    fuzz.property_of(lambda v, p: replies.append(fuzz.check_request(service, v, p)), fuzz.requests(),
                     SLOW_EXAMPLES // 2)()
    ok = sum(r["ok"] for r in replies)
    assert 0 < ok < len(replies)  # both paths were exercised
