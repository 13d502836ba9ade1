"""The compiled fast paths of ``bus.schema`` against its reference paths.

``decode`` / ``encode`` try straight-line code generated from the field tables and fall
back to ``_decode_full`` / ``_encode_full`` (the reference: every check in table order,
the precise error) whenever anything is unusual. These tests check that the two give the
same result, value types included, or the same ``SchemaError`` text, on the fuzz corpus,
on targeted mutations of the golden values and on random valid messages; and that the
fast path really is taken for the messages of every tick.
"""

from __future__ import annotations

import dataclasses
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings

from bus import schema
from bus.messages import Decision, Diagnostics, Observation, Obstacle, Packet
from bus.schema import MESSAGES, STRUCTS, SchemaError, decode, encode
from tests.bus.golden_values import GOLDEN
from tests.bus.strategies import message_strategy
from tests.bus.test_fuzz import _WEIRD, GOLDEN as GOLDEN_BYTES, Fuzzer

TYPES = sorted(MESSAGES)


def same(a, b) -> bool:
    """Equal values of identical types all the way down (floats by ``repr``: -0.0, nan)."""
    if type(a) is not type(b):
        return False
    if dataclasses.is_dataclass(a):
        return all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if type(a) in (tuple, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if type(a) is dict:
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if type(a) is float:
        return repr(a) == repr(b)
    return a == b


def outcome(fn, *args, **kw):
    try:
        return "ok", fn(*args, **kw)
    except SchemaError as exc:
        return "schema", (str(exc), exc.path, exc.what)
    except Exception as exc:  # noqa: BLE001 -- compared, not hidden
        return "other", (type(exc), str(exc))


def same_outcome(a, b) -> bool:
    return a[0] == b[0] and (same(a[1], b[1]) if a[0] == "ok" else a[1] == b[1])


# --- the fast path is taken --------------------------------------------------------------


@pytest.mark.parametrize("name", TYPES)
def test_golden_messages_take_the_fast_paths(name):
    top = msgpack.unpackb(GOLDEN_BYTES[name], raw=False, use_list=False)
    fast, version = schema._FAST_DECODE[name]
    assert version == MESSAGES[name].version
    assert same(fast(top), GOLDEN[name])  # no _Fallback raised
    wire = schema._FAST_ENCODE[type(GOLDEN[name])](GOLDEN[name])
    assert msgpack.packb(wire, use_bin_type=True) == GOLDEN_BYTES[name]


def test_tick_messages_take_the_fast_paths():
    pk = tuple(Packet(i, 7 + i, 1.5, (10.0 * i, -3.25), (0.5, -0.0), 1.5, 600.0, 0.0, 0.0, -2.5)
               for i in range(4))
    obs = Observation(5, 0.5, 2, (1.0, 2.0), (0.0, 0.0), (Obstacle((3.0, 4.0), 1.0),), pk)
    cmd = Decision(5, 2, (0.1, -0.2), pk[0], Diagnostics(h_min=math.inf, qp_status="solved"))
    for msg in (obs, cmd, pk[0], Decision(5, 2, (0.0, 0.0))):
        wire = schema._FAST_ENCODE[type(msg)](msg)
        top = msgpack.unpackb(msgpack.packb(wire, use_bin_type=True), raw=False, use_list=False)
        assert same(schema._FAST_DECODE[top["type"]][0](top), msg)


# --- decode: same outcome as the reference ------------------------------------------------


def test_decode_matches_reference_on_fuzz_corpus():
    fz = Fuzzer(4242)
    n_ok = 0
    for _ in range(30000):
        _, data, _ = fz.case()
        a, b = outcome(decode, data), outcome(schema._decode_full, data)
        assert same_outcome(a, b), (data, a, b)
        n_ok += a[0] == "ok"
    assert n_ok > 1000


_EDGE_VALUES = [*_WEIRD, -0.0, 0.0, 5e-324, -5e-324, 2**53, -(2**53), 2**53 + 1, 65535, 65536,
                2**63 - 1, 2**63, [0.0, 1.0], (0.0, 1.0), [1, 2], [0.0, math.inf], [2**60, 0.0],
                [True, 0.0], {"c": [0.0, 0.0], "r": 1.0}, [{"c": [0.0, 0.0], "r": 1.0}], "solved",
                "x" * 64, "x" * 65, math.inf]


def _mutations(name):
    """Every field of the golden message (nested ones too) replaced by every edge value,
    or deleted; plus an extra key at every level."""
    base = msgpack.unpackb(GOLDEN_BYTES[name], raw=False)

    def paths(node, prefix=()):
        if isinstance(node, dict):
            for k, v in node.items():
                yield prefix + (k,)
                yield from paths(v, prefix + (k,))
        elif isinstance(node, list):
            for i, v in enumerate(node):
                yield prefix + (i,)
                yield from paths(v, prefix + (i,))

    for path in list(paths(base)):
        for value in [*_EDGE_VALUES, ...]:
            m = msgpack.unpackb(GOLDEN_BYTES[name], raw=False)
            node = m
            for p in path[:-1]:
                node = node[p]
            if value is ...:
                if isinstance(node, dict):
                    del node[path[-1]]
                    node["zz_extra"] = [1, {"a": None}]
            else:
                node[path[-1]] = value
            yield msgpack.packb(m, use_bin_type=True)
            try:
                yield msgpack.packb(m, use_bin_type=True, use_single_float=True)
            except OverflowError:  # 1e308 as float32
                pass


@pytest.mark.parametrize("name", TYPES)
def test_decode_matches_reference_on_mutated_golden(name):
    for data in _mutations(name):
        a, b = outcome(decode, data), outcome(schema._decode_full, data)
        assert same_outcome(a, b), (data, a, b)


def test_decode_matches_reference_on_other_inputs():
    g = GOLDEN_BYTES["obs"]
    for data in (bytearray(g), memoryview(g), "x", None, g + b"\x00", g[:-1], b"", b"\xc1",
                 b"\x00" * 70000, msgpack.packb({"type": "obs", "v": True}),
                 msgpack.packb({"type": "obs", "v": 1.0}), msgpack.packb({"type": ["obs"], "v": 1}),
                 msgpack.packb({"type": {"a": 1}, "v": 1}), msgpack.packb({"type": "nope", "v": 1})):
        a, b = outcome(decode, data), outcome(schema._decode_full, data)
        assert same_outcome(a, b), (data, a, b)


# --- encode: same outcome as the reference ------------------------------------------------


@pytest.mark.parametrize("name", TYPES)
def test_encode_matches_reference_on_random_messages(name):
    @settings(max_examples=80, deadline=None)
    @given(message_strategy(name))
    def check(msg):
        data = encode(msg)
        assert data == schema._encode_full(msg, True) == schema._encode_full(msg, False)
        assert encode(msg, validate=False) == data

    check()


_ATTR_VALUES = [*_WEIRD, -0.0, 5e-324, 2**53 + 1, 65536, 2**63, np.float64(1.5), np.float32(2.5),
                np.int64(3), np.float64("nan"), [1.0, 2.0], (1.0, 2.0), (1, 2), (1.0, 2.0, 3.0),
                np.array([1.0, 2.0]), (np.float64(1.0), 2.0), "1.5", Packet(0, 0, 0.0, (0.0, 0.0),
                (0.0, 0.0), 1.0, 1.0, 0.0, 0.0), Diagnostics(), Obstacle((0.0, 0.0), 1.0), (), [],
                (Obstacle((0.0, 0.0), 1.0),), [Obstacle((0.0, 0.0), 1.0)], {"a": 1}, {"a": None},
                "x" * 64, "x" * 65, "\ud800", math.inf, object()]


def _attr_mutations(value, prefix=()):
    """(description, mutated value) for every attribute, nested ones too."""
    for f in dataclasses.fields(value):
        for new in _ATTR_VALUES:
            yield prefix + (f.name, repr(new)[:30]), dataclasses.replace(value, **{f.name: new})
        sub = getattr(value, f.name)
        if dataclasses.is_dataclass(sub):
            for d, inner in _attr_mutations(sub, prefix + (f.name,)):
                yield d, dataclasses.replace(value, **{f.name: inner})
        elif type(sub) is tuple and sub and dataclasses.is_dataclass(sub[0]):
            for d, inner in _attr_mutations(sub[0], prefix + (f.name, 0)):
                yield d, dataclasses.replace(value, **{f.name: (inner, *sub[1:])})


@pytest.mark.parametrize("name", TYPES)
def test_encode_matches_reference_on_mutated_values(name):
    for desc, msg in _attr_mutations(GOLDEN[name]):
        for validate in (True, False):
            a = outcome(encode, msg, validate=validate)
            b = outcome(schema._encode_full, msg, validate)
            assert same_outcome(a, b), (desc, validate, a, b)


def test_encode_matches_reference_on_non_messages():
    for msg in (None, {"type": "stop"}, 1, STRUCTS, Diagnostics(), Obstacle((0.0, 0.0), 1.0)):
        for validate in (True, False):
            a = outcome(encode, msg, validate=validate)
            b = outcome(schema._encode_full, msg, validate)
            assert same_outcome(a, b), (msg, a, b)
