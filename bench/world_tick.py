"""Benchmark: the world's CPU per tick over the swarm size N, without agents or Zenoh.

    python bench/world_tick.py [--n 5,10,20,50,100] [--duration 20] [--rounds 3]
                               [--scenario scenarios/paper_free.toml] [--set KEY=VALUE ...] [--json FILE]

What the world process of a lockstep run does per tick, isolated from the agents' controllers
and the Zenoh transport (``bench/scale.py`` measures those, over real processes): the run loop
(``world.truth.loop.run_loop``: ``World.observe``, ``World.apply`` with the acoustic channel, the
recorder with every packet event, the summary), plus the lockstep engine's codec work, every
observation encoded (``bus.schema``) and every command decoded. The agents are stand-ins that
cost next to nothing and are timed apart (their CPU is subtracted): each answers its
observation with a small constant command and a full packet every tick, as the real
controllers do, so the channel carries N (N - 1) copies per tick as in a real run.

For each N the scenario gets ``swarm.n = N``, an N-entry ``swarm.capability`` (1.0, 1.5, ...,
3.0 repeated, Table 1's values), and a start square wide enough for N AUVs 51 m apart
(half width max(300, 50 sqrt(N)) m). Printed per N: the world CPU per tick (``time.process_time``,
median over ``--rounds``; the N values alternate within a round; the tick loop only, from the
first observations to the last tick: not the world's set-up, the summary, nor the recorder's last
flush, a share of the rows that is the same for every N), the part of it spent
encoding observations, and the ratio to the smallest N; then the growth exponent b of
world ms ~ N^b (least squares on log-log). ``python bench/against.py REV -- bench/world_tick.py``
compares with an earlier commit.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bus import schema  # noqa: E402
from bus.messages import Decision, Diagnostics, Packet  # noqa: E402
from world.truth.loop import run_loop  # noqa: E402
from world.truth.recording import RecordingSink  # noqa: E402
from world.errors import ScenarioError  # noqa: E402
from world.truth.scenario import load_scenario  # noqa: E402

CAPABILITIES = (1.0, 1.5, 2.0, 2.5, 3.0)


def _encoder():
    """How this tree's lockstep engine encodes one tick's observations."""
    many = getattr(schema, "encode_many", None)
    if many is not None:
        return many
    return lambda msgs: [schema.encode(m) for m in msgs]


class StandInAgents:
    """An agent pool with the lockstep engine's codec work on the world side (observations
    encoded, commands decoded) and agents that cost next to nothing (timed in ``agent_s``)."""

    name = "world_tick"

    def __init__(self, n: int):
        self.n = n
        self.encode_many = _encoder()
        self.agent_s = 0.0
        self.encode_s = 0.0
        self.loop_s = None  # CPU from the first observations out to close(): the tick loop
        self._obs = None

    def send(self, world, observations) -> None:
        t0 = time.process_time()
        if self.loop_s is None:
            self.loop_s = -t0
        live = [o for o in observations if o is not None]
        self.encode_many(live)
        self.encode_s += time.process_time() - t0
        self._obs = observations

    def collect(self, world) -> dict:
        observations, self._obs = self._obs, None
        t0 = time.process_time()
        wire = []
        for o in observations:
            if o is None:
                continue
            i = o.agent
            e = CAPABILITIES[i % len(CAPABILITIES)]
            pkt = Packet(sender=i, seq=o.k, t_sent=o.t, p=o.p, v=o.v, capability=e, r_sense_m=600.0,
                         workload=900.0 * e, ratio=900.0, ratio_rate=0.0)
            u = 0.05 * ((i % 3) - 1)
            d = Decision(k=o.k, agent=i, u=(u, -u), packet=pkt,
                         diagnostics=Diagnostics(workload=900.0 * e, ratio=900.0, area_m2=1.0e6))
            wire.append(schema.encode(d))
        self.agent_s += time.process_time() - t0
        out = {}
        for data in wire:  # the world decodes every command (lockstep)
            d = schema.decode(data)
            out[d.agent] = d
        return out

    def close(self) -> None:
        if self.loop_s is not None:
            self.loop_s += time.process_time()


def scenario_for(path: str, n: int, duration: float, overrides: list[str]):
    caps = [CAPABILITIES[i % len(CAPABILITIES)] for i in range(n)]
    half = max(300.0, 50.0 * math.sqrt(n))
    return load_scenario(path, [f"swarm.n={n}", f"swarm.capability={caps!r}", f"swarm.start_half_width_m={half!r}",
                                f"duration_s={duration!r}", *overrides])


def measure(sc, tmp: Path, tag: str) -> dict:
    pool = StandInAgents(sc.swarm.n)
    summary = run_loop(sc, pool, [RecordingSink(sc, tmp / tag, engine=pool.name)], progress=False)
    ticks = summary["ticks"]
    return {"world_ms": (pool.loop_s - pool.agent_s) / ticks * 1e3, "encode_ms": pool.encode_s / ticks * 1e3,
            "sha": summary["trajectory_sha256"], "delivered": summary["packets_delivered"]}


def fit_exponent(ns: list[int], ms: list[float]) -> float:
    """b of ms ~ a N^b, least squares on (log N, log ms)."""
    x = [math.log(n) for n in ns]
    y = [math.log(m) for m in ms]
    mx, my = statistics.fmean(x), statistics.fmean(y)
    return sum((a - mx) * (b - my) for a, b in zip(x, y)) / sum((a - mx) ** 2 for a in x)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", default="5,10,20,50,100", help="swarm sizes, comma separated (default 5,10,20,50,100)")
    p.add_argument("--duration", type=float, default=20.0, metavar="SECONDS", help="simulated per run (default 20)")
    p.add_argument("--rounds", type=int, default=3, metavar="R", help="rounds over all N (default 3)")
    p.add_argument("--scenario", default=str(REPO / "scenarios" / "paper_free.toml"))
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    args = p.parse_args(argv)
    try:
        ns = [int(x) for x in args.n.split(",")]
        if not ns or min(ns) < 1:
            raise ValueError
    except ValueError:
        print(f"bench/world_tick.py: --n: expected comma-separated integers >= 1, found {args.n!r}", file=sys.stderr)
        return 2
    if args.rounds < 1:
        print(f"bench/world_tick.py: --rounds: expected an integer >= 1, found {args.rounds}", file=sys.stderr)
        return 2
    try:
        scenarios = {n: scenario_for(args.scenario, n, args.duration, args.overrides) for n in ns}
    except (ScenarioError, OSError) as exc:
        print(f"bench/world_tick.py: --scenario/--set: {exc}", file=sys.stderr)
        return 2
    runs: dict[int, list[dict]] = {n: [] for n in ns}
    with tempfile.TemporaryDirectory(prefix="bench-world-tick-") as tmp:
        for r in range(args.rounds):
            for n in (ns if r % 2 == 0 else ns[::-1]):
                runs[n].append(measure(scenarios[n], Path(tmp), f"n{n}-r{r}"))
    fig: dict = {"duration_s": args.duration, "rounds": args.rounds, "overrides": args.overrides, "n": {}}
    for n in ns:
        fig["n"][str(n)] = {"world_ms": statistics.median(x["world_ms"] for x in runs[n]),
                            "encode_ms": statistics.median(x["encode_ms"] for x in runs[n]),
                            "delivered_per_tick": runs[n][0]["delivered"] / round(args.duration / scenarios[n].dt_s),
                            "same_trajectory": len({x["sha"] for x in runs[n]}) == 1}
    base = fig["n"][str(ns[0])]["world_ms"]
    print(f"world CPU per tick (run loop + lockstep codec, stand-in agents), {args.duration:g} s simulated, "
          f"medians of {args.rounds} round(s)")
    for n in ns:
        f = fig["n"][str(n)]
        f["over_first"] = f["world_ms"] / base
        print(f"  N = {n:4d}: world {f['world_ms']:8.3f} ms/tick (encode obs {f['encode_ms']:7.3f} ms), "
              f"x{f['over_first']:6.2f} of N = {ns[0]}, {f['delivered_per_tick']:.0f} copies delivered/tick")
    if len(ns) > 1:
        fig["exponent"] = fit_exponent(ns, [fig["n"][str(n)]["world_ms"] for n in ns])
        print(f"  growth exponent (world ms ~ N^b, least squares on log-log): b = {fig['exponent']:.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(fig, indent=2) + "\n", encoding="utf-8")
    return 0 if all(f["same_trajectory"] for f in fig["n"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
