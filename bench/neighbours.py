"""Benchmark: an agent's per-step neighbour work by inbox size: ``schema.decode`` of an ``obs``
with n packets, the neighbour table's update and the beliefs handed to the partition
(``Controller._neighbour_columns`` where the tree has it, else ``Controller._neighbours``).

    python bench/neighbours.py [--n 4,10,20,50,99] [--repeats 11] [--number 500] [--json FILE]

Median CPU us per call (``time.process_time``) over ``--repeats`` of ``--number`` calls, the
sizes interleaved; ``python bench/against.py REV -- bench/neighbours.py`` compares trees.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def cases(sizes: list[int]) -> dict:
    import numpy as np

    from agent.controllers import Controller
    from bus import schema
    from bus.inbox import Inbox
    from bus.messages import Observation, Packet
    from world.truth.scenario import load_scenario
    from world.truth.sim import controller_config

    s = load_scenario(REPO / "scenarios/swarm_100.toml", ["agent.robust=true"])
    out = {}
    for n in sizes:
        pk = tuple(Packet(sender=i, seq=190 + i, t_sent=19.0, p=(4600.0 + 41.3 * (i % 10), 4600.0 + 39.7 * (i // 10)),
                          v=(-2.06 + 0.01 * i, -2.4 + 0.02 * i), capability=1.0 + 0.5 * (i % 5), r_sense_m=600.0,
                          workload=926.02 + i, ratio=617.35 + 3.1 * i, ratio_rate=-38.83 + i) for i in range(1, n + 1))
        data = schema.encode(Observation(k=191, t=19.1, agent=0, p=(4561.0, 4562.0), v=(2.55, -2.07),
                                         inbox=Inbox.of(pk)))
        ctl = Controller(controller_config(s, 0), np.random.default_rng(0))
        beliefs = getattr(ctl, "_neighbour_columns", None) or ctl._neighbours

        def call(ctl=ctl, data=data, beliefs=beliefs):
            obs = schema.decode(data)
            ctl._table.update(obs.inbox, 0, obs.t, False)
            return beliefs(obs.t)

        call()
        out[f"n{n}"] = call
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", default="4,10,20,50,99")
    p.add_argument("--repeats", type=int, default=11)
    p.add_argument("--number", type=int, default=500)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    calls = cases([int(x) for x in a.n.split(",")])
    samples = {k: [] for k in calls}
    for _ in range(a.repeats):
        for k, fn in calls.items():
            t0 = time.process_time()
            for _ in range(a.number):
                fn()
            samples[k].append((time.process_time() - t0) / a.number * 1e6)
    med = {k: statistics.median(v) for k, v in samples.items()}
    for k, v in med.items():
        print(f"  {k:6s} decode + update + beliefs {v:8.2f} us CPU")
    if a.json is not None:
        a.json.write_text(json.dumps(med, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
