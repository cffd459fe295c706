"""The settings tables (runtime.settings) are what the validators accept, and the docs hold them verbatim.

For each file kind (rtd's configuration, a scenario, a campaign spec):
- the docs contain the generated table between its markers (`python -m daemon.config --doc` etc.);
- every table (and array of tables) refuses an unknown key with exactly its declared keys as "known";
  an open table's own validator refuses one too;
- every key the shipped examples use is declared;
- every declared key set to its default parses, and the dataclass behind a section has exactly the
  declared keys, with the declared defaults and types;
- every machine-readable range and choice of the `allowed` column is what the validator enforces: just
  outside is refused naming the key, a closed bound and every choice are accepted; a wrong type is refused
  naming the key.
"""
from __future__ import annotations

import copy
import dataclasses
import subprocess
import sys
import tomllib
import typing
from pathlib import Path

import pytest

from runtime.settings import REQUIRED, Computed, Range, SettingsTable, begin_marker, end_marker
from vehicle.params import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def toml(path: Path) -> dict:
    return tomllib.loads(path.read_text())


# ---- the three file kinds: table, parser, base documents ----------------------------------------------------

def _rtd():
    from daemon import config as C
    from wire.dronecan import CAN_KEYS

    minimal = {"reference": {"type": "paper_dubins"}}
    waypoints = {"reference": {"type": "waypoints", "points": [[0.0, 0.0, 1.0], [5.0, 0.0, 1.0]], "speed": 0.2}}
    can = {**minimal, "output": "can", "can": {"interface": "slcan", "channel": "socket://127.0.0.1:1"}}
    ardusub = toml(ROOT / "daemon/config/ardusub-example.toml")
    split = {**minimal, "estimator": {"enabled": True}, "odometry": {"rate_hz": 5.0}}   # what "split" needs

    def base(key: str) -> dict:
        if key == "odometry.streams":
            return split
        if key == "rc_override" or key.startswith("rc_override."):
            return ardusub
        if key == "can" or key.startswith("can."):
            return can
        if key.split(".")[-1] in WAYPOINT_KEYS and key.startswith("reference."):
            return waypoints
        return minimal

    def parse(d, path: Path = ROOT / "daemon/config/test.toml"):
        return C.config_from_dict(d, str(path), path.parent)

    key_sets = {"": C.TOP_KEYS, "can": CAN_KEYS}
    examples = sorted((ROOT / "daemon/config").glob("*.toml"))
    return C.RTD_SETTINGS, parse, base, key_sets, examples, "daemon.config"


def _scenario():
    from sitl import scenario as Sc

    paper = toml(ROOT / "sitl/scenarios/paper.toml")
    pipeline = toml(ROOT / "sitl/scenarios/pipeline.toml")
    faults = toml(ROOT / "sitl/scenarios/field-thruster-dies.toml")
    pushes = toml(ROOT / "sitl/scenarios/field-push.toml")

    def base(key: str) -> dict:
        if key.startswith("thruster_faults"):
            return faults
        if key.startswith("pushes"):
            return pushes
        if key.split(".")[-1] in WAYPOINT_KEYS and key.startswith("reference."):
            return pipeline
        return paper

    def parse(d, path: Path = ROOT / "sitl/scenarios/paper.toml"):
        return Sc.scenario_from_dict(d, str(path))

    examples = sorted((ROOT / "sitl/scenarios").glob("*.toml"))
    return Sc.SCENARIO_SETTINGS, parse, base, {"": Sc._TOP_KEYS}, examples, "sitl.scenario"


def _campaign():
    from sitl import campaign as Ca

    def parse(d, path: Path = ROOT / "sitl/campaigns/test.toml"):
        return Ca.spec_from_dict(d, path.parent, str(path))

    examples = sorted((ROOT / "sitl/campaigns").glob("*.toml"))
    return Ca.CAMPAIGN_SETTINGS, parse, lambda key: {"scenario": "paper"}, {"": Ca._SPEC_KEYS}, examples, "sitl.campaign"


WAYPOINT_KEYS = {"points", "speed", "turn_radius", "yaw", "start_time"}
KINDS = {"rtd": _rtd, "scenario": _scenario, "campaign": _campaign}
#: a closed bound of `allowed` that a cross-key rule refuses in the base document (the reason)
BOUND_CROSS_CHECKED = {
    "loop.rate_hz": "1 Hz: below the BLF law's minimum rate (about 40 Hz with Table I), and 0.2 s freshness",
    "odometry.latency_s": "10 s: above the latency the BLF gains tolerate (tracking/latency.py; 5 ms at 100 Hz without [estimator])",
}
#: validators outside these modules that name a key as "<table>: <what>: ..." (the leaf still named)
LOOSE_NAMES = {"reference.speed", "reference.turn_radius"}


@pytest.fixture(scope="module", params=sorted(KINDS))
def kind(request):
    return request.param, KINDS[request.param]()


def keys_of(table: SettingsTable, pred) -> list:
    return [s for s in table if pred(s)]


def put(d: dict, key: str, value) -> dict:
    """A deep copy of `d` with the dotted `key` set ("a[].b": in the first element of array a)."""
    d = copy.deepcopy(d)
    node = d
    parts = key.split(".")
    for p in parts[:-1]:
        if p.endswith("[]"):
            node = node.setdefault(p[:-2], [{}])[0]
        else:
            node = node.setdefault(p, {})
    last = parts[-1]
    node[last[:-2] if last.endswith("[]") else last] = value
    return d


def shown(key: str) -> str:
    """How an error names `key` ("a[].b" -> "a[0].b"; the array "a[]" itself -> "a")."""
    return key[:-2] if key.endswith("[]") else key.replace("[]", "[0]")


def refused(parse, d, key: str) -> str:
    with pytest.raises(ConfigError) as e:
        parse(d)
    msg = str(e.value)
    if key in LOOSE_NAMES:
        table, _, leaf = key.rpartition(".")
        assert msg.startswith(table) and leaf in msg, msg
    else:
        assert msg.startswith(shown(key)), f"{key}: {msg}"
    return msg


# ---- the docs -------------------------------------------------------------------------------------------------

def test_docs_hold_the_generated_table(kind):
    name, (table, _, _, _, _, module) = kind
    doc = ROOT / table.doc
    text = doc.read_text()
    assert begin_marker(table.name) in text and end_marker(table.name) in text, f"{doc}: no markers"
    start = text.index(begin_marker(table.name))
    block = text[start:text.index(end_marker(table.name)) + len(end_marker(table.name))]
    assert block == table.doc_block(), f"{doc.name}: the settings table is out of date (python -m {module} --doc)"


def test_update_doc_replaces_the_block_between_the_markers():
    from runtime.settings import replace_block
    from sitl.campaign import CAMPAIGN_SETTINGS as T
    stale = f"intro\n{begin_marker(T.name)}\n| old |\n{end_marker(T.name)}\nrest\n"
    assert replace_block(stale, T) == f"intro\n{T.doc_block()}\nrest\n"
    with pytest.raises(ValueError):
        replace_block("no markers", T)


def test_doc_command_prints_the_table():
    out = subprocess.run([sys.executable, "-m", "sitl.campaign", "--doc"], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    from sitl.campaign import CAMPAIGN_SETTINGS
    assert out.returncode == 0 and out.stdout == CAMPAIGN_SETTINGS.doc_block() + "\n"


# ---- unknown keys ---------------------------------------------------------------------------------------------

def test_every_table_refuses_an_unknown_key_listing_its_declared_keys(kind):
    name, (table, parse, base, _, _, _) = kind
    tables = [""] + [s.key for s in table if s.type == "table" and not s.open]
    for t in tables:
        key = f"{t}.zz_unknown" if t else "zz_unknown"
        d = put(base(key), key, 1)
        known = ", ".join(sorted(table.children(t)))
        with pytest.raises(ConfigError) as e:
            parse(d)
        assert str(e.value) == f"{shown(key)}: unknown key (known: {known})", (t, str(e.value))


def test_open_tables_are_checked_by_their_own_validators(kind):
    name, (table, parse, base, _, _, _) = kind
    for s in table:
        if not s.open or s.key == "can.bus_options":      # documented: handed to can.Bus unvalidated
            continue
        key = f"{s.key}.zz_unknown"
        with pytest.raises(ConfigError) as e:
            parse(put(base(key), key, [1.0] if s.key == "grid" else 1.0))
        assert "zz_unknown" in str(e.value), str(e.value)


def test_table_keys_are_the_validators_key_sets(kind):
    name, (table, _, _, key_sets, _, _) = kind
    for t, keys in key_sets.items():
        assert {k.removesuffix("[]") for k in table.children(t)} == set(keys), t


# ---- examples and defaults -------------------------------------------------------------------------------------

def used_keys(table: SettingsTable, d: dict, prefix: str = ""):
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else k
        if key + "[]" in table.by_key:
            yield key + "[]"
            for x in v:
                yield from used_keys(table, x, key + "[]")
            continue
        yield key
        s = table.by_key.get(key)
        if isinstance(v, dict) and s is not None and not s.open:
            yield from used_keys(table, v, key)


def test_shipped_examples_use_declared_keys_and_parse(kind):
    name, (table, parse, _, _, examples, _) = kind
    assert examples
    for path in examples:
        d = toml(path)
        undeclared = sorted(set(used_keys(table, d)) - set(table.by_key))
        assert not undeclared, f"{path.name}: {undeclared}"
        parse(d, path)


def _plain(v):
    return [_plain(x) for x in v] if isinstance(v, (list, tuple)) else v


def test_every_key_set_to_its_default_parses(kind):
    name, (table, parse, base, _, _, _) = kind
    n = 0
    for s in table:
        if s.default is REQUIRED or isinstance(s.default, Computed):
            continue
        d = base(s.key)
        if s.type == "table" and "." not in s.key and s.key.rstrip("[]") in d:
            continue            # the base needs its own table (e.g. [rc_override] with rc_override output)
        parse(put(d, s.key, copy.deepcopy(s.default)))
        n += 1
    assert n > 0.6 * len(table.settings)


HINT_TYPES = {float: "number", int: "integer", bool: "boolean", str: "string"}


def _hint_type(hint) -> str:
    if hint in HINT_TYPES:
        return HINT_TYPES[hint]
    if isinstance(hint, type) and issubclass(hint, str):      # a str Enum (e.g. Boundaries.centre) is a string
        return "string"
    args = typing.get_args(hint)
    return _hint_type(args[0]) + "[]"


def test_sections_are_their_dataclasses(kind):
    """The declared keys of a section are its dataclass's fields, with the same defaults and types."""
    name, (table, _, _, _, _, _) = kind
    from tracking.laws import CONTROLLERS, gains_for
    gains = {f"controller.{law}": type(gains_for(law, {}, law)) for law in CONTROLLERS}
    sections = {**table.sections, **(gains if name in ("rtd", "scenario") else {})}   # both hold the gain tables
    assert len(sections) >= {"rtd": 15, "scenario": 10, "campaign": 0}[name]
    for section, cls in sections.items():
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        assert set(table.children(section)) == set(fields), section
        for k, f in fields.items():
            s = table[f"{section}.{k}"]
            assert s.type == _hint_type(hints[k]), s.key
            if f.default is dataclasses.MISSING:
                assert s.default is REQUIRED, s.key
            elif s.default is not REQUIRED and not isinstance(s.default, Computed):  # required where used
                assert _plain(s.default) == _plain(f.default), s.key


def test_scenario_top_level_defaults_are_what_an_absent_key_gives():
    from sitl.scenario import SCENARIO_SETTINGS, scenario_from_dict
    d = toml(ROOT / "sitl/scenarios/paper.toml")
    for key in ("duration_s", "seed", "control_rate_hz", "plant_step_s", "thrust_scale", "description"):
        absent = {k: v for k, v in d.items() if k != key}
        assert getattr(scenario_from_dict(absent), key) == SCENARIO_SETTINGS[key].default, key


# ---- ranges, choices, types ------------------------------------------------------------------------------------

def _outside(r: Range, integer: bool):
    """Values just beyond each bound."""
    step = 1 if integer else None
    for b, is_open, sign in ((r.lo, r.lo_open, -1), (r.hi, r.hi_open, +1)):
        if b is None:
            continue
        if is_open:
            yield int(b) if integer else b
        else:
            yield int(b) + sign * step if integer else b + sign * max(1e-6, 1e-6 * abs(b))


def test_ranges_are_what_the_validators_enforce(kind):
    name, (table, parse, base, _, _, _) = kind
    probed = 0
    for s in table:
        r = s.range
        if r is None or s.type not in ("number", "integer"):
            continue
        integer = s.type == "integer"
        for v in _outside(r, integer):
            assert not r.contains(v)
            refused(parse, put(base(s.key), s.key, v), s.key)
        for b, is_open in ((r.lo, r.lo_open), (r.hi, r.hi_open)):
            if b is not None and not is_open and s.key not in BOUND_CROSS_CHECKED:
                parse(put(base(s.key), s.key, int(b) if integer else float(b)))
        probed += 1
    assert probed >= {"rtd": 50, "scenario": 20, "campaign": 4}[name]


def test_choices_are_what_the_validators_enforce(kind):
    name, (table, parse, base, _, _, _) = kind
    for s in table:
        for c in s.choices:
            # a reference type with the keys it needs
            d = base("reference.points" if c in ("waypoints", "path") else "reference.z_d") if s.key == "reference.type" \
                else base(s.key)
            parse(put(d, s.key, c))
        if s.choices:
            refused(parse, put(base(s.key), s.key, "zz_bogus"), s.key)
    assert sum(bool(s.choices) for s in table) >= {"rtd": 10, "scenario": 5, "campaign": 1}[name]   # probed


WRONG = {"number": "1.0", "integer": 1.5, "boolean": "true", "string": 1.5, "table": 1}


def test_wrong_types_are_refused_naming_the_key(kind):
    name, (table, parse, base, _, _, _) = kind
    for s in table:
        if "|" in s.type:
            v = True                        # no union here takes a boolean
        elif s.type.endswith("[]"):
            v = "x"
        else:
            v = WRONG[s.type]
        msg = refused(parse, put(base(s.key), s.key, v), s.key)
        assert "expected" in msg, msg


def test_range_parsing():
    assert Range.parse("[1, 2000] Hz") == Range(1.0, 2000.0)
    assert Range.parse("(0, 600] s") == Range(0.0, 600.0, True, False)
    assert Range.parse("0..255") == Range(0.0, 255.0)
    assert Range.parse("> 0") == Range(0.0, None, True)
    assert Range.parse(">= 1") == Range(1.0, None)
    assert Range.parse("> sqrt(eps_1b)") is None and Range.parse("a link URL") is None
    assert not Range(0.0, 1.0, False, True).contains(1.0) and Range(0.0, 1.0).contains(1.0)


@pytest.mark.parametrize("scenario, kw", [("paper", {}), ("sitl/scenarios/pipeline.toml", {}),
                                          ("sitl/scenarios/field-noise-ins.toml", {}),     # its [estimator]
                                          ("bluerov2", {"autopilot": "ardusub"}),
                                          ("paper", {"output": "both", "can_url": "socket://127.0.0.1:5"})])
def test_configs_rt_sitl_writes_for_rtd_use_declared_keys(scenario, kw):
    """`rt-sitl demo` / `soak` / `bench` hand rtd a configuration built from the scenario: it must parse."""
    from daemon.config import RTD_SETTINGS, config_from_dict
    from sitl.demo import daemon_config_for
    from sitl.scenario import load_scenario
    sc = load_scenario(str(ROOT / scenario) if scenario.endswith(".toml") else scenario)
    d = daemon_config_for(sc, scenario, "blf", 14560, 14551, Path("/tmp/rt-log.npz"), False, **kw)
    assert set(used_keys(RTD_SETTINGS, d)) <= set(RTD_SETTINGS.by_key)
    config_from_dict(d, "demo", ROOT)


def test_parameter_protocol_keys_are_declared_with_their_types():
    """Every MAVLink parameter (daemon.params) sets a declared key of a numeric type."""
    from daemon.config import RTD_SETTINGS
    from daemon.params import PARAMS
    for p in PARAMS:
        assert p.key in RTD_SETTINGS.by_key, p.key
        assert RTD_SETTINGS[p.key].type in ("number", "integer", "boolean"), p.key
