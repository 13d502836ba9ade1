"""Fuzz ``bus.schema.decode``: 10^5 random and mutated messages.

Nothing but ``SchemaError`` may escape; every message the decoder accepts must be valid
(the validating encoder re-encodes it and it decodes to the same value); the mutations
known to be invalid (truncations, deleted required fields) must all be rejected and the
ones known to be valid (an extra unknown key, a deleted optional field) accepted. Seeded
``numpy`` RNG, no hypothesis, for speed. ``AUVSWARM_FUZZ_N`` overrides the count.
"""

from __future__ import annotations

import collections
import math
import os
import time

import msgpack
import numpy as np
import pytest

from bus.schema import MESSAGES, STRUCTS, SchemaError, decode, encode
from tests.bus.golden_values import golden_bytes

N = int(os.environ.get("AUVSWARM_FUZZ_N", "100000"))
SEED = 20260512

#: the corpus: every type's golden vector, and the relay vectors (the packet's ``rl`` list and
#: the inbox's ``rl`` records); ``TYPE_OF``: the message type of each
TYPE_OF = {name: name for name in MESSAGES} | {"packet_relay": "packet", "obs_relay": "obs"}
GOLDEN = {name: golden_bytes(name) for name in sorted(TYPE_OF)}

_WEIRD = [None, True, False, 0, -1, 1, 2**63, 2**64 - 1, -(2**63), 2**53 + 1, 1.5, -0.0,
          math.nan, math.inf, -math.inf, 1e308, 5e-324, "", "x", "proposed", "a" * 300,
          "\u00e9\u4e2d", b"", b"\x00\xff", [], [1.0], [1.0, 2.0], [math.nan, 1.0], [1, 2, 3],
          ["a", "b"], {}, {"a": 1}, {"pos": [0.0, 0.0]}, msgpack.ExtType(1, b"x"),
          msgpack.ExtType(127, b"\x00" * 4), msgpack.Timestamp(0, 0)]


def _paths(node, prefix=()):
    """Every (path, is_required_key) in a plain msgpack value, depth first."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append(prefix + (k,))
            out.extend(_paths(v, prefix + (k,)))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append(prefix + (i,))
            out.extend(_paths(v, prefix + (i,)))
    return out


def _required_keys():
    """Wire keys that are required in some struct, by struct name (plus type/v). A records
    map (the inbox and its relay; bus/SCHEMA.md, "The inbox") requires ``n`` and ``rows``;
    ``rl`` itself is optional."""
    out = {name: {f.key for f in s.fields if f.required} for name, s in STRUCTS.items()}
    out["inbox"] = {"n", "rows"}
    out["inbox.rl"] = {"n", "rows"}
    return out


REQUIRED = _required_keys()
_NESTED_OF = {("obs", "inbox"): "inbox", ("inbox", "rl"): "inbox.rl", ("cmd", "pkt"): "packet",
              ("obs", "obst"): "obstacle", ("cmd", "diag"): "diag", ("packet", "rl"): "state"}


def _struct_at(msg_type: str, path: tuple) -> str | None:
    """The struct (or records map) whose map holds the last key of ``path`` (None: inside
    a config tree or a vector)."""
    struct = msg_type
    for p in path[:-1]:
        if isinstance(p, int):
            continue
        if (struct, p) in _NESTED_OF:
            struct = _NESTED_OF[struct, p]
        else:
            return None
    return struct


class Fuzzer:
    def __init__(self, seed: int):
        self.rng = np.random.default_rng(np.random.SeedSequence(seed))
        self.names = list(GOLDEN)
        self.wires = {n: msgpack.unpackb(b, raw=False) for n, b in GOLDEN.items()}
        self.paths = {n: _paths(w) for n, w in self.wires.items()}

    # --- random values
    def value(self, depth: int = 0):
        r = self.rng
        kind = int(r.integers(0, 10 if depth < 3 else 7))
        if kind == 0:
            return _WEIRD[int(r.integers(len(_WEIRD)))]
        if kind == 1:
            return int(r.integers(-(2**63), 2**63 - 1, dtype=np.int64)) >> int(r.integers(0, 64))
        if kind == 2:
            return float(r.standard_normal() * 10.0 ** int(r.integers(-3, 8)))
        if kind == 3:
            return float(np.frombuffer(r.bytes(8), dtype=np.float64)[0])  # any bit pattern
        if kind == 4:
            return r.bytes(int(r.integers(0, 12))).decode("latin-1")
        if kind == 5:
            return r.bytes(int(r.integers(0, 12)))
        if kind == 6:
            return bool(r.integers(2))
        if kind == 7:
            return [self.value(depth + 1) for _ in range(int(r.integers(0, 5)))]
        if kind == 8:
            keys = ["type", "v", "k", "t", "id", "pos", "vel", "inbox", "x", "u", "diag"]
            return {keys[int(r.integers(len(keys)))]: self.value(depth + 1)
                    for _ in range(int(r.integers(0, 6)))}
        return [float(r.standard_normal()), float(r.standard_normal())]

    # --- cases: (category, data, expectation) with expectation in {None, "reject", "accept"}
    def case(self):
        r = self.rng
        c = int(r.integers(0, 100))
        name = self.names[int(r.integers(len(self.names)))]
        g, msg_type = GOLDEN[name], TYPE_OF[name]
        if c < 15:
            return "random bytes", r.bytes(int(r.integers(0, 400))), "maybe"
        if c < 25:
            return "truncation", g[: int(r.integers(0, len(g)))], "reject"
        if c < 50:
            b = bytearray(g)
            for pos in r.integers(0, len(b) * 8, size=int(r.integers(1, 5))):
                b[pos // 8] ^= 1 << (pos % 8)
            return "bit flips", bytes(b), "maybe"
        if c < 60:
            b = bytearray(g)
            i = int(r.integers(0, len(b)))
            op = int(r.integers(3))
            if op == 0:
                b[i:i] = r.bytes(int(r.integers(1, 8)))
            elif op == 1:
                del b[i:i + int(r.integers(1, 8))]
            else:
                b[i] = int(r.integers(256))
            return "byte splices", bytes(b), "maybe"
        if c < 70:
            v = self.value()
            if r.integers(2):  # a map that looks like a message
                v = {"type": msg_type, "v": MESSAGES[msg_type].version, **(v if isinstance(v, dict) else {"x": v})}
            return "random structures", msgpack.packb(v, use_bin_type=True), "maybe"
        # structural mutations of a golden message
        w = msgpack.unpackb(g, raw=False)
        paths = self.paths[name]
        path = paths[int(r.integers(len(paths)))]
        node = w
        for p in path[:-1]:
            node = node[p]
        last = path[-1]
        op = int(r.integers(3))
        if op == 0 and isinstance(node, dict):
            struct = _struct_at(msg_type, path)
            del node[last]
            if last in ("type", "v") and len(path) == 1:
                expect = "reject"
            elif struct is None:
                expect = "maybe"
            else:
                expect = "reject" if last in REQUIRED[struct] else "accept"
            return "field deleted", msgpack.packb(w, use_bin_type=True), expect
        if op == 1 and isinstance(node, dict) and _struct_at(msg_type, path) is not None:
            node["zz_" + str(int(r.integers(1000)))] = self.value()
            return "extra field", msgpack.packb(w, use_bin_type=True), "accept"
        node[last] = self.value()
        return "value replaced", msgpack.packb(w, use_bin_type=True), "maybe"


def run_fuzz(n: int, seed: int = SEED):
    fz = Fuzzer(seed)
    counts = collections.defaultdict(collections.Counter)
    escapes, wrong = [], []
    for _ in range(n):
        cat, data, expect = fz.case()
        try:
            msg = decode(data)
        except SchemaError as exc:
            counts[cat]["rejected"] += 1
            if expect == "accept":
                wrong.append((cat, data, str(exc)))
            continue
        except Exception as exc:  # noqa: BLE001 -- the point of the test
            escapes.append((cat, data, repr(exc)))
            continue
        counts[cat]["accepted"] += 1
        if expect == "reject":
            wrong.append((cat, data, "accepted"))
        if decode(encode(msg)) != msg:  # accepted => valid by the encoder's rules
            wrong.append((cat, data, "re-encode differs"))
    return counts, escapes, wrong


def _report(counts) -> str:
    lines = [f"{'category':18} {'accepted':>9} {'rejected':>9}"]
    for cat in sorted(counts):
        lines.append(f"{cat:18} {counts[cat]['accepted']:9d} {counts[cat]['rejected']:9d}")
    tot_a = sum(c["accepted"] for c in counts.values())
    tot_r = sum(c["rejected"] for c in counts.values())
    lines.append(f"{'total':18} {tot_a:9d} {tot_r:9d}")
    return "\n".join(lines)


def test_fuzz_decode_only_raises_schema_error():
    t0 = time.perf_counter()
    counts, escapes, wrong = run_fuzz(N)
    elapsed = time.perf_counter() - t0
    print(f"\nfuzz: {N} messages in {elapsed:.1f} s\n{_report(counts)}")
    assert not escapes, escapes[:5]
    assert not wrong, wrong[:5]
    assert sum(sum(c.values()) for c in counts.values()) == N
    assert counts["truncation"]["accepted"] == 0 and counts["truncation"]["rejected"] > 0
    for cat in ("random bytes", "bit flips", "byte splices", "random structures",
                "field deleted", "value replaced"):
        assert counts[cat]["rejected"] > 0, cat
    assert counts["extra field"]["accepted"] > 0


def test_fuzz_is_deterministic():
    assert run_fuzz(500, seed=1)[0] == run_fuzz(500, seed=1)[0]


@pytest.mark.parametrize("depth", [100, 2000, 100000])
def test_deeply_nested_input_is_rejected(depth):
    data = b"\x91" * depth + b"\xc0"  # [[[...nil...]]]
    with pytest.raises(SchemaError):
        decode(data)
    data = b"\x81\xa1a" * depth + b"\xc0"  # {"a": {"a": ...}}
    with pytest.raises(SchemaError):
        decode(data)
