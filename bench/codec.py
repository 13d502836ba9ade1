"""Benchmark: per-message cost of ``bus.schema``, this tree against another (a baseline).

    python bench/codec.py [--base /work/base] [--repeats 21] [--number 2000]

The messages of every tick as the engines send them (an ``obs`` with 4 inbox packets and
2 obstacles, a ``cmd`` with a packet and full diagnostics, a ``packet`` as an acoustic
frame): ``schema.encode`` / ``schema.decode`` (``encode_frame`` / ``decode_frame``) and
plain ``msgpack`` (the floor: no checks, no dataclasses). Each tree runs in its own
process (``--worker``, the tree first on ``sys.path``); the parent alternates them
(this tree, base, this tree, ...) so that both see the same machine load, and prints the
median us per call over ``--repeats`` and the ratio this tree / base.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def tick_messages():
    """Messages shaped like those of a paper run (all plain floats, as the engines send)."""
    from bus.messages import Decision, Diagnostics, Observation, Obstacle, Packet

    pk = tuple(Packet(sender=i, seq=190 + i, t_sent=19.0, p=(2585.19 + 37.1 * i, 2390.18 - 11.3 * i),
                      v=(-2.06, -2.4 + 0.3 * i), capability=1.0 + 0.5 * i, r_sense_m=600.0,
                      workload=926.02 * (i + 1), ratio=617.35 * (i + 1) / (1.0 + 0.5 * i),
                      ratio_rate=-38.83 + i)
               for i in range(5))
    obs = Observation(k=191, t=19.1, agent=0, p=(2621.57, 2302.55), v=(2.55, -2.07),
                      obstacles=(Obstacle((3200.0, 1900.0), 250.0), Obstacle((2000.0, 2600.0), 300.0)),
                      inbox=pk[1:])
    diag = Diagnostics(workload=2466.70, ratio=2466.70, area_m2=6597838.02, grad_norm=2303.14, slack=0.0,
                       h_min=17.68, n_active=5, qp_status="solved", fallbacks=0, perturbed=False,
                       compute_ms=0.1749, n_neighbours=4, info_age_s=0.1)
    cmd = Decision(k=191, agent=0, u=(1.5, 0.1304), packet=pk[0], diagnostics=diag)
    return {"obs": obs, "cmd": cmd, "packet": pk[0]}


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
        out[f"{label} encode"] = lambda enc=enc, msg=msg: enc(msg)
        out[f"{label} unpackb"] = lambda body=body: msgpack.unpackb(body, raw=False, use_list=False)
        out[f"{label} packb"] = lambda wire=wire: msgpack.packb(wire, use_bin_type=True)
    return out


def worker(number: int) -> None:
    """One repeat of every case in this process: prints {case: us per call} as JSON."""
    out = {}
    for name, fn in cases().items():
        fn()
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        out[name] = (time.perf_counter() - t0) / number * 1e6
    print(json.dumps(out))


def run(tree: Path, number: int) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    res = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", "--number", str(number)],
                         cwd=tree, env=env, capture_output=True, text=True, check=True)
    return json.loads(res.stdout)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", type=Path, default=Path("/work/base"), help="the baseline tree")
    p.add_argument("--repeats", type=int, default=21)
    p.add_argument("--number", type=int, default=2000, help="calls per case and repeat")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        sys.path.insert(0, os.getcwd())
        worker(args.number)
        return 0
    trees = {"this": REPO, "base": args.base.resolve()}
    samples: dict[str, dict[str, list[float]]] = {t: {} for t in trees}
    for _ in range(args.repeats):
        for t, tree in trees.items():
            for case, us in run(tree, args.number).items():
                samples[t].setdefault(case, []).append(us)
    med = {t: {c: statistics.median(v) for c, v in s.items()} for t, s in samples.items()}
    print(f"codec: median us per call over {args.repeats} interleaved repeats of {args.number} calls "
          f"(this tree: {REPO}, base: {trees['base']})")
    print(f"{'':24s} {'this':>8s} {'base':>8s} {'this/base':>10s}")
    for case in med["this"]:
        a, b = med["this"][case], med["base"].get(case, float("nan"))
        print(f"{case:24s} {a:8.2f} {b:8.2f} {a / b:9.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
