"""The ratio rate dR_i/dt each packet carries (the neighbours' first-order hold of R_i): a
finite difference between steps whose cells were cut by the same neighbours, 0 across a change
of that set. At the paper's start every agent hears its neighbours first at t = 0.1 s and its
cell shrinks from its sensing disk to its Voronoi cell in that one step (R 9080 -> 2409): a
difference across it is -2e4 to -7e4 /s, which a predicting neighbour would extrapolate to
R_j = 0."""

from __future__ import annotations

from agent.controllers import Controller
from world.truth.loop import run_inproc
from world.truth.scenario import load_scenario


def _rates(monkeypatch, tmp_path, overrides):
    seen = []
    step = Controller.step

    def recording_step(self, obs):
        d = step(self, obs)
        seen.append((float(obs.t), d.agent, d.packet.ratio_rate, len(obs.inbox)))
        return d

    monkeypatch.setattr(Controller, "step", recording_step)
    run_inproc(load_scenario("scenarios/paper_obstacles.toml", overrides), tmp_path, progress=False)
    return seen


def test_the_first_packets_carry_no_rate_across_the_first_neighbours(monkeypatch, tmp_path):
    seen = _rates(monkeypatch, tmp_path, ["duration_s=3", "run.record_packets=false"])
    first_heard = {a: min(t for t, b, _, n in seen if b == a and n) for a in range(5)}
    assert all(t == 0.1 for t in first_heard.values())
    assert all(r == 0.0 for t, a, r, _ in seen if t <= first_heard[a])
    # from then on a rate of the cells' motion: R_i ~ 1e3 - 1e4 moving at tens per second
    assert max(abs(r) for _, _, r, _ in seen) < 500.0
    assert any(r != 0.0 for t, a, r, _ in seen if t > 0.15)

