"""Property-based fuzzing of the mission-file and campaign-file readers.

The contract (README "Commands"): a bad value stops the reader with a MissionError naming the file and the
field, exit 2; nothing else (no OverflowError, TypeError, KeyError, AttributeError traceback). Each example takes
one of the shipped files and puts random values (any TOML type, huge integers, nan, inf, tables where numbers
belong) at one to three of its fields, or an unknown field beside them.
"""
from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import load_config
from companion.missionfile import MissionError, dump_toml
from experiments.campaign.config import load_campaign
from sim_bridge.mission import load_bridge_mission

ROOT = Path(__file__).resolve().parents[2]
FUZZ = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                         HealthCheck.function_scoped_fixture])

keys = st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=8)       # bare TOML keys: the file parses
numbers = st.one_of(st.integers(-10, 10**6), st.integers(min_value=2**63, max_value=10**400), st.just(-(10**400)),
                    st.floats(allow_nan=True, allow_infinity=True), st.just(0), st.just(-1))
urls = st.builds("{}://{}:{}".format, st.sampled_from(["udpin", "udpout", "tcpin", "tcpout", "serial", "udp", ""]),
                 st.sampled_from(["127.0.0.1", "0.0.0.0", "", "localhost", "[::1]", "/dev/ttyACM0", "a:b"]),
                 st.text("0123456789\u00b2:x", max_size=7))              # [link] url, Zenoh endpoints
scalars = st.one_of(st.booleans(), numbers, st.text(st.characters(blacklist_categories=("Cs",)), max_size=12),
                    st.just(""), st.just("../x"), urls)
values = st.one_of(scalars, st.lists(scalars, max_size=5), st.dictionaries(keys, scalars, max_size=3),
                   st.lists(st.dictionaries(st.sampled_from(["north", "east", "kind", "start_s"]), scalars,
                                            max_size=3), min_size=1, max_size=2))


def fields(doc, prefix=()) -> list[tuple]:
    """Every (path to a value) of a parsed TOML document, nested tables and arrays of tables included."""
    out = []
    for k, v in doc.items():
        here = (*prefix, k)
        out.append(here)
        if isinstance(v, dict):
            out += fields(v, here)
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for i, x in enumerate(v):
                out += fields(x, (*here, i))
    return out


def put(doc, path: tuple, value) -> None:
    for k in path[:-1]:
        doc = doc[k]
    doc[path[-1]] = value


@st.composite
def mutated(draw, name: str):
    doc = tomllib.loads((ROOT / "missions" / name).read_text())
    paths = fields(doc)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(paths))
        if draw(st.integers(0, 5)) == 0:           # an unknown field beside it
            path = (*path[:-1], draw(keys))
        try:
            put(doc, path, draw(values))
        except (TypeError, KeyError, IndexError):  # an earlier change replaced a parent of this path
            pass
    return doc


def read_all(path: Path, readers) -> None:
    for read in readers:
        try:
            read(path)
        except MissionError:
            pass


MISSION_READERS = (load_bridge_mission, load_config)


@pytest.mark.parametrize("name, readers", [
    ("default.toml", MISSION_READERS),
    ("companion_example.toml", MISSION_READERS),
    ("multi.toml", (load_bridge_mission, lambda p: load_config(p, vehicle="f450a"))),
    ("campaign.toml", (load_campaign,)),
    ("faults.toml", (load_campaign,)),
])
def test_a_mission_or_campaign_file_with_any_bad_values_is_a_mission_error(tmp_path, name, readers):
    @FUZZ
    @given(doc=mutated(name))
    def check(doc):
        p = tmp_path / name
        p.write_text(dump_toml(doc))
        read_all(p, readers)

    check()


ADDRESSES = {("link", "url"): False, ("mavlink", "target"): False, ("zenoh", "listen"): True,
             ("zenoh", "connect"): True, ("camera_feed", "connect"): True, ("camera_feed", "listen"): True}
addresses = st.one_of(urls, st.builds("{}/{}:{}".format, st.sampled_from(["tcp", "udp", "x", ""]),
                                      st.sampled_from(["127.0.0.1", "", "[::1]", "h"]),
                                      st.text("0123456789\u00b2:x", max_size=7)),
                      st.text("0123456789\u00b2:./x", max_size=12))


@pytest.mark.parametrize("field", ADDRESSES)
def test_any_address_in_an_address_field_is_read_or_a_mission_error(tmp_path, field):
    """Where a URL or an endpoint goes (a list of them where the field is a list), which the fuzz above rarely
    reaches with one."""
    @FUZZ
    @given(address=addresses)
    def check(address):
        doc = tomllib.loads((ROOT / "missions" / "default.toml").read_text())
        doc[field[0]][field[1]] = [address] if ADDRESSES[field] else address
        p = tmp_path / "m.toml"
        p.write_text(dump_toml(doc))
        read_all(p, MISSION_READERS)

    check()
