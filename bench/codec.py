"""Benchmark: per-message cost of ``bus.schema`` on the messages of one tick.

    python bench/codec.py [--repeats 21] [--number 2000] [--msgspec] [--json FILE]

The messages of every tick as the engines send them (an ``obs`` with 4 inbox packets and
2 obstacles, a ``cmd`` with a packet and full diagnostics, a ``packet`` as an acoustic
frame, and ``obs100``: an ``obs`` of 99 packets, what an agent of an N = 100 swarm decodes
every tick): ``schema.encode`` / ``schema.decode`` (``encode_frame`` / ``decode_frame``), and plain
``msgpack`` on the same bytes as the baseline of the same run (the floor: no checks, no
dataclasses). Printed: the median CPU us per call (``time.process_time``: the figure a busy
machine disturbs least) over ``--repeats`` of ``--number`` calls, and the ratio to plain msgpack.
``python bench/against.py REV -- bench/codec.py`` compares with an earlier commit.

``--msgspec`` also times msgspec (the alternative ``bus/schema.py`` weighs): decoding into
msgspec Structs built from ``bus.schema.STRUCTS`` (same keys, bounds and defaults; no
``type``/``v`` check), and that plus the conversion into the frozen ``bus.messages``
dataclasses the program uses (msgspec cannot rename dataclass fields). Only ``cmd`` since
obs v2: msgspec Structs cannot express the inbox's records (bus/SCHEMA.md, "The inbox").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def tick_messages():
    """Messages shaped like those of a paper run (all plain floats, as the engines send)."""
    from bus import messages
    from bus.messages import Decision, Diagnostics, Observation, Obstacle, Packet

    try:
        from bus.inbox import Inbox
        inbox = Inbox.of
    except ImportError:  # a tree before the inbox records
        inbox = tuple

    pk = tuple(Packet(sender=i, seq=190 + i, t_sent=19.0, p=(2585.19 + 37.1 * i, 2390.18 - 11.3 * i),
                      v=(-2.06, -2.4 + 0.3 * i), capability=1.0 + 0.5 * i, r_sense_m=600.0,
                      workload=926.02 * (i + 1), ratio=617.35 * (i + 1) / (1.0 + 0.5 * i),
                      ratio_rate=-38.83 + i)
               for i in range(5))
    obs = Observation(k=191, t=19.1, agent=0, p=(2621.57, 2302.55), v=(2.55, -2.07),
                      obstacles=(Obstacle((3200.0, 1900.0), 250.0), Obstacle((2000.0, 2600.0), 300.0)),
                      inbox=inbox(pk[1:]))
    diag = Diagnostics(workload=2466.70, ratio=2466.70, area_m2=6597838.02, grad_norm=2303.14, slack=0.0,
                       h_min=17.68, n_active=5, qp_status="solved", fallbacks=0, perturbed=False,
                       compute_ms=0.1749, n_neighbours=4, info_age_s=0.1)
    cmd = Decision(k=191, agent=0, u=(1.5, 0.1304), packet=pk[0], diagnostics=diag)
    # an observation at N = 100 with the paper's perfect channel: every other AUV's packet
    # (README "Scaling"; what each agent of scenarios/swarm_100.toml decodes every tick)
    pk99 = tuple(Packet(sender=i, seq=190 + i, t_sent=19.0, p=(4600.0 + 41.3 * (i % 10), 4600.0 + 39.7 * (i // 10)),
                        v=(-2.06 + 0.01 * i, -2.4 + 0.02 * i), capability=1.0 + 0.5 * (i % 5), r_sense_m=600.0,
                        workload=926.02 + i, ratio=617.35 + 3.1 * i, ratio_rate=-38.83 + i)
                 for i in range(1, 100))
    obs100 = Observation(k=191, t=19.1, agent=0, p=(4561.0, 4562.0), v=(2.55, -2.07), obstacles=(), inbox=inbox(pk99))
    return {"obs": obs, "cmd": cmd, "packet": pk[0], "obs100": obs100}


def cases() -> dict:
    """name -> zero-argument call, for the tree this process imported."""
    import msgpack

    from bus import schema

    out = {}
    for name, msg in tick_messages().items():
        enc, dec = (schema.encode_frame, schema.decode_frame) if name == "packet" else (schema.encode, schema.decode)
        data = enc(msg)
        assert dec(data) == msg
        body = data[:-4] if name == "packet" else data
        wire = msgpack.unpackb(body, raw=False, use_list=False)
        label = "packet frame" if name == "packet" else name
        out[f"{label} decode"] = lambda dec=dec, data=data: dec(data)
        if name == "obs100":  # the decode and every inbox row as an object (what a per-row consumer pays)
            out[f"{label} decode+rows"] = lambda dec=dec, data=data: tuple(dec(data).inbox)
        out[f"{label} encode"] = lambda enc=enc, msg=msg: enc(msg)
        out[f"{label} unpackb"] = lambda body=body: msgpack.unpackb(body, raw=False, use_list=False)
        out[f"{label} packb"] = lambda wire=wire: msgpack.packb(wire, use_bin_type=True)
    return out


def msgspec_cases() -> dict:
    """name -> call: msgspec decoding of the tick's obs and cmd (``--msgspec``)."""
    from typing import Annotated, Any, Optional

    import msgspec

    from bus import schema

    big, made = sys.float_info.max, {}
    finite = Annotated[float, msgspec.Meta(ge=-big, le=big)]

    def typ(f):
        if f.kind == "int":
            return Annotated[int, msgspec.Meta(ge=int(f.lo), le=int(f.hi))]
        if f.kind == "float":
            low = {"gt": f.lo} if f.lo_open else {"ge": -big if f.lo is None else f.lo}
            return Annotated[float, msgspec.Meta(**low, **({} if f.inf_ok else {"le": big}))]
        if f.kind == "str":
            rule = {"pattern": f"^(?:{f.pattern})\\Z"} if f.pattern else {"min_length": f.min_len, "max_length": f.max_len}
            return Annotated[str, msgspec.Meta(**rule)]
        if f.kind in ("struct", "optional", "list"):
            sub = struct(f.sub)
            return {"struct": sub, "optional": Optional[sub],
                    "list": Annotated[tuple[sub, ...], msgspec.Meta(max_length=f.max_items)]}[f.kind]
        return {"vec2": tuple[finite, finite], "bool": bool, "tree": dict[str, Any]}[f.kind]

    def struct(name):
        if name not in made:
            s = schema.STRUCTS[name]
            rows = []
            for f, df in zip(s.fields, dataclasses.fields(s.cls)):
                if f.required:
                    default = msgspec.field(name=f.key)
                elif f.kind == "struct":
                    default = msgspec.field(name=f.key, default_factory=struct(f.sub))
                else:
                    default = msgspec.field(name=f.key, default=df.default)
                rows.append((f.attr, typ(f), default))
            made[name] = msgspec.defstruct(f"W{name}", rows, frozen=True)
        return made[name]

    def to_dataclass(w, name):
        s, values = schema.STRUCTS[name], []
        for f in s.fields:
            x = getattr(w, f.attr)
            if f.kind == "list":
                x = tuple(to_dataclass(it, f.sub) for it in x)
            elif f.sub and x is not None:
                x = to_dataclass(x, f.sub)
            values.append(x)
        return s.cls(*values)

    out = {}
    for label, msg in tick_messages().items():
        name = next(n for n, m in schema.MESSAGES.items() if m.cls is type(msg))
        if label == "packet" or any(f.kind == "records" for f in schema.STRUCTS[name].fields):
            continue
        dec, data = msgspec.msgpack.Decoder(struct(name)).decode, schema.encode(msg)
        assert to_dataclass(dec(data), name) == msg
        out[f"{label} msgspec Struct"] = lambda dec=dec, data=data: dec(data)
        out[f"{label} msgspec+dataclass"] = lambda dec=dec, data=data, name=name: to_dataclass(dec(data), name)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=21)
    p.add_argument("--number", type=int, default=2000, help="calls per case and repeat")
    p.add_argument("--msgspec", action="store_true", help="also time msgspec decoding (msgspec installed)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the figures as JSON")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.number < 1:
        print(f"bench/codec.py: --repeats/--number: expected >= 1, found {args.repeats}/{args.number}",
              file=sys.stderr)
        return 2
    calls = {**cases(), **(msgspec_cases() if args.msgspec else {})}
    samples: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(args.repeats):
        for name, fn in calls.items():  # interleaved: every case sees the same load
            fn()
            t0 = time.process_time()
            for _ in range(args.number):
                fn()
            samples[name].append((time.process_time() - t0) / args.number * 1e6)
    med = {name: statistics.median(v) for name, v in samples.items()}
    print(f"codec: median CPU us per call over {args.repeats} repeats of {args.number} calls")
    for name, us in med.items():
        label, _, op = name.rpartition(" ")
        floor = med.get(f"{label} {'unpackb' if op == 'decode' else 'packb'}")
        ratio = f"  x{us / floor:.2f} plain msgpack" if floor and op in ("decode", "encode") else ""
        print(f"  {name:28s} {us:8.2f}{ratio}")
    if args.json is not None:
        args.json.write_text(json.dumps(med, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
