"""Hypothesis strategies for every message type, derived from ``bus.schema.STRUCTS``."""

from __future__ import annotations

from hypothesis import strategies as st

from tests.bus.records import row
from bus.fields import STRUCTS, Field

_MAX_ITEMS = 4  # keep generated lists short


def _float(f: Field):
    lo = f.lo if f.lo is not None else -1e12
    hi = f.hi if f.hi is not None else 1e12
    s = st.floats(min_value=lo, max_value=hi, exclude_min=f.lo_open, allow_nan=False,
                  allow_infinity=False)
    return st.one_of(s, st.just(float("inf"))) if f.inf_ok else s


_finite = st.floats(min_value=-1e9, max_value=1e9, allow_nan=False, allow_infinity=False)

_tree_leaf = st.one_of(st.text(max_size=8), st.integers(-(2**63), 2**63 - 1), st.booleans(),
                       st.floats(allow_nan=False))
_tree = st.recursive(_tree_leaf, lambda ch: st.one_of(
    st.lists(ch, max_size=3),
    st.dictionaries(st.text(min_size=1, max_size=8), ch, max_size=3)), max_leaves=12)


def field_strategy(f: Field):
    k = f.kind
    if k == "int":
        return st.integers(int(f.lo), int(f.hi))
    if k == "float":
        return _float(f)
    if k == "vec2":
        return st.tuples(_finite, _finite)
    if k == "str":
        if f.pattern:
            return st.from_regex(f.pattern, fullmatch=True)
        return st.text(min_size=f.min_len, max_size=min(f.max_len, 20))
    if k == "bool":
        return st.booleans()
    if k == "struct":
        return struct_strategy(f.sub)
    if k == "optional":
        return st.one_of(st.none(), struct_strategy(f.sub))
    if k == "list":
        return st.lists(struct_strategy(f.sub), max_size=_MAX_ITEMS).map(tuple)
    if k == "records":  # rows (bus.messages.ROWS) made from the struct's dataclass values
        return st.lists(struct_strategy(f.sub).map(row), max_size=_MAX_ITEMS).map(tuple)
    if k == "tree":
        return st.dictionaries(st.text(min_size=1, max_size=8), _tree, max_size=4)
    raise ValueError(k)


def struct_strategy(name: str):
    s = STRUCTS[name]
    return st.builds(s.cls, **{f.attr: st.deferred(lambda f=f: field_strategy(f)) for f in s.fields})


def message_strategy(type_name: str):
    return struct_strategy(type_name)
