import time

import numpy as np
import pytest

from world.truth.metrics import (
    compute_metrics, ctime, input_metrics, obstacle_distance, pair_distance_min, ratio_spread,
)

from tests.world.reference_metrics import OnlineMetrics


def test_ratio_spread_is_population_std():
    std, cv = ratio_spread(np.array([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]))
    assert std[0] == pytest.approx(np.sqrt(2.0 / 3.0))  # ddof = 0
    assert cv[0] == pytest.approx(np.sqrt(2.0 / 3.0) / 2.0)
    assert np.isnan(cv[1])  # mean 0: undefined
    std, cv = ratio_spread(np.array([[1.0, 2.0, 100.0]]), alive=np.array([[True, True, False]]))
    assert std[0] == pytest.approx(0.5) and cv[0] == pytest.approx(0.5 / 1.5)


@pytest.mark.parametrize("cv, expected", [
    ([0.5, 0.2, 0.009, 0.01, 0.001], 2.0),      # <= threshold counts as converged
    ([0.5, 0.005, 0.02, 0.005, 0.001], 3.0),     # a later excursion resets it
    ([0.001, 0.001, 0.001], 0.0),               # converged from the start
    ([0.001, 0.001, 0.02], None),                # not converged at the end: N/A
    ([0.5, np.nan, 0.001], 2.0),                 # undefined counts as not converged
    ([0.001, 0.001, np.nan], None),
    ([], None),
])
def test_ctime_definition(cv, expected):
    t = np.arange(len(cv), dtype=float)
    assert ctime(t, np.array(cv, dtype=float)) == expected


def test_ctime_threshold_keyword():
    assert ctime(np.array([0.0, 1.0]), np.array([0.05, 0.04]), threshold=0.05) == 0.0


def hand_made_run():
    # 4 ticks, 2 agents, one obstacle of radius 10 at (100, 0); d_safe = 5
    t = np.array([0.0, 0.1, 0.2, 0.3])
    p = np.array([
        [[0.0, 0.0], [20.0, 0.0]],   # pair 20, obstacle surface 70
        [[0.0, 0.0], [4.0, 0.0]],    # pair 4 < 5: AUV violation
        [[86.0, 0.0], [0.0, 0.0]],   # agent 0 at 4 m from the surface: obstacle violation
        [[95.0, 0.0], [98.0, 0.0]],  # both inside the obstacle, pair 3: both kinds
    ])
    ratios = np.array([[1.0, 3.0], [2.0, 2.0], [2.0, 2.02], [2.0, 2.01]])
    compute = np.array([[1.0, 2.0], [1.0, np.nan], [3.0, 1.0], [1.0, 1.0]])
    return t, p, ratios, compute


def test_metrics_on_hand_made_arrays():
    t, p, ratios, compute = hand_made_run()
    m = compute_metrics(t=t, p=p, ratios=ratios, obstacle_centers=[[100.0, 0.0]], obstacle_radii=[10.0],
                        d_safe_m=5.0, compute_ms=compute)
    assert m.violations_auv == 2 and m.violations_obstacle == 2 and m.violations == 3
    assert m.mad_m == pytest.approx(3.0)
    assert m.mod_signed_m == pytest.approx(-8.0) and m.mod_m == 0.0
    assert m.ccost == pytest.approx(0.005)
    assert m.ccost_cv == pytest.approx(0.005 / 2.005)
    assert m.ctime_s == pytest.approx(0.1)
    assert m.runtime_ms == pytest.approx(10.0 / 7.0)  # the NaN entry is ignored
    assert set(m.as_dict()) >= {"ccost", "ccost_cv", "ctime_s", "mod_m", "mad_m", "violations", "runtime_ms"}


def test_threshold_is_strict():
    t = np.array([0.0])
    p = np.array([[[0.0, 0.0], [50.0, 0.0]]])
    m = compute_metrics(t=t, p=p, ratios=np.ones((1, 2)), obstacle_centers=[[0.0, 100.0]],
                        obstacle_radii=[50.0], d_safe_m=50.0)
    assert m.violations == 0 and m.mad_m == 50.0 and m.mod_m == 50.0


def test_no_obstacles_single_agent():
    m = compute_metrics(t=np.array([0.0, 1.0]), p=np.zeros((2, 1, 2)), ratios=np.ones((2, 1)), d_safe_m=50.0)
    assert m.mod_m is None and m.mad_m is None and m.violations == 0 and m.runtime_ms is None
    assert m.ccost == 0.0 and m.ctime_s == 0.0


def test_shape_errors():
    with pytest.raises(ValueError, match=r"^t, p, ratios: expected shapes"):
        compute_metrics(t=np.zeros(3), p=np.zeros((2, 2, 2)), ratios=np.zeros((2, 2)), d_safe_m=1.0)


def test_online_equals_batch():
    rng = np.random.default_rng(3)
    K, N = 300, 4
    t = np.arange(K) * 0.1
    p = np.cumsum(rng.normal(scale=20.0, size=(K, N, 2)), axis=0) + 500.0
    ratios = 900.0 + rng.normal(size=(K, N)) * np.linspace(50.0, 0.1, K)[:, None]
    compute = rng.uniform(0.1, 1.0, (K, N))
    alive = np.ones((K, N), dtype=bool)
    alive[100:150, 2] = False
    u = rng.choice([-1.5, -0.5, 0.5, 1.5], size=(K, N, 2))
    kw = dict(obstacle_centers=[[400.0, 400.0], [700.0, 600.0]], obstacle_radii=[50.0, 80.0], d_safe_m=50.0)
    batch = compute_metrics(t=t, p=p, ratios=ratios, compute_ms=compute, alive=alive, u=u, dt_s=0.1,
                            u_max=[1.5, 1.5, 1.5, 0.6], **kw)
    assert batch.input_reversals > 0 and batch.input_tv_mps3 > 0
    online = OnlineMetrics(dt_s=0.1, u_max=[1.5, 1.5, 1.5, 0.6], **kw)
    for k in range(K):
        online.update(t[k], p[k], ratios[k], compute_ms=compute[k], alive=alive[k], u=u[k])
    res = online.result()
    for name, value in batch.as_dict().items():
        assert getattr(res, name) == pytest.approx(value), name


# ----------------------------------------------------------------------------- input metrics

def test_constant_command_has_no_variation_and_no_reversal():
    u = np.broadcast_to([1.5, -1.5], (50, 3, 2))
    m = input_metrics(u, 0.1, 1.5)
    assert m == {"input_tv_mps3": 0.0, "input_reversals": 0, "input_energy": pytest.approx(4.5)}


def test_alternating_box_command():
    """Agent 0 flips between the corners (1.5, 1.5) and (-1.5, -1.5) every tick, agent 1 holds
    still: |du| = 3 sqrt 2 per tick for one agent in two, so tv = 3 sqrt 2 / 0.1 / 2; every
    tick after the first is a reversal; energy = (4.5 + 0) / 2."""
    K = 11
    u = np.zeros((K, 2, 2))
    u[:, 0, :] = np.where(np.arange(K) % 2 == 0, 1.5, -1.5)[:, None]
    m = input_metrics(u, 0.1, 1.5)
    assert m["input_tv_mps3"] == pytest.approx(3.0 * np.sqrt(2.0) / 0.1 / 2.0)
    assert m["input_reversals"] == K - 1
    assert m["input_energy"] == pytest.approx(4.5 / 2.0)


@pytest.mark.parametrize("a, b, u_max, reversal", [
    (1.01, -1.01, 1.5, True),    # beyond 2/3 u_max = 1 on both sides
    (0.99, -1.5, 1.5, False),    # starts inside the band: not near-full-box
    (1.5, -0.99, 1.5, False),
    (-1.2, 1.2, 1.5, True),      # the mirror
    (0.5, -0.5, 0.6, True),      # per agent u_max: 2/3 of 0.6 = 0.4
    (1.5, 1.5, 1.5, False),
])
def test_reversal_definition(a, b, u_max, reversal):
    u = np.array([[[0.0, a]], [[0.0, b]]])  # one agent, the y axis
    assert input_metrics(u, 0.1, [u_max])["input_reversals"] == int(reversal)


def test_input_metrics_in_the_summary(tmp_path):
    """summary.json carries the three input metrics of the applied commands."""
    from world.truth.loop import run_inproc
    from world.truth.recording import load_run
    from world.truth.scenario import load_scenario

    s = load_scenario("scenarios/paper_free.toml", ["duration_s=3", "run.record_packets=false"])
    r = run_inproc(s, tmp_path / "run", progress=False)
    rec = load_run(tmp_path / "run")
    expected = input_metrics(rec.u, s.dt_s, 1.5)
    assert {k: r[k] for k in expected} == pytest.approx(expected)
    assert r["input_tv_mps3"] > 0 and r["input_energy"] > 0


def test_vectorised_speed():
    K, N = 15000, 5
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 5000, (K, N, 2))
    t0 = time.perf_counter()
    compute_metrics(t=np.arange(K) * 0.1, p=p, ratios=rng.uniform(900, 910, (K, N)),
                    obstacle_centers=[[2500, 3300], [1800, 1900], [3200, 1900]], obstacle_radii=[300, 250, 250],
                    d_safe_m=50.0, compute_ms=np.ones((K, N)))
    assert time.perf_counter() - t0 < 1.0  # typically ~15 ms


def test_distance_helpers_shapes():
    p = np.zeros((3, 4, 2))
    assert pair_distance_min(p).shape == (3,)
    assert obstacle_distance(p, np.zeros((0, 2)), np.zeros(0)).shape == (3, 4)


def test_sensed_fraction_on_a_uniform_density():
    """Uniform phi on a 1000 m square: the share is the area of the discs' union inside it."""
    from world.truth.metrics import coverage_grid, sensed_fraction

    flat = lambda q: np.ones(q.shape[:-1])  # noqa: E731
    q, w = coverage_grid(flat, (0.0, 0.0, 1000.0, 1000.0), n=400)
    assert w.sum() == pytest.approx(1e6)
    one = sensed_fraction([[500.0, 500.0]], 300.0, q, w)
    assert one == pytest.approx(np.pi * 0.09, rel=2e-3)
    # two disjoint discs of the same radius: twice; the same disc twice: once
    assert sensed_fraction([[250.0, 250.0], [750.0, 750.0]], 200.0, q, w) == pytest.approx(2 * np.pi * 0.04, rel=3e-3)
    assert sensed_fraction([[500.0, 500.0], [500.0, 500.0]], 300.0, q, w) == one
    # one radius per agent; a disc that covers the square; no agent
    assert sensed_fraction([[500.0, 500.0], [0.0, 0.0]], [300.0, 1.0], q, w) == pytest.approx(one, rel=1e-3)
    assert sensed_fraction([[500.0, 500.0]], 800.0, q, w) == 1.0
    assert sensed_fraction(np.zeros((0, 2)), 300.0, q, w) == 0.0
    # a hole (an obstacle interior that is not workload) leaves the total and the sensed part
    qh, wh = coverage_grid(flat, (0.0, 0.0, 1000.0, 1000.0), [((500.0, 500.0), 100.0)], n=400)
    assert wh.sum() == pytest.approx(1e6 - np.pi * 1e4, rel=2e-3)
    assert sensed_fraction([[500.0, 500.0]], 100.0, qh, wh) == pytest.approx(0.0, abs=1e-3)


def test_summary_has_sensed_coverage_and_bytes_per_packet(tmp_path):
    from world.truth.loop import run_inproc
    from world.truth.scenario import load_scenario

    s = load_scenario("scenarios/paper_obstacles_sensing.toml", ["duration_s=1.0", "run.record_packets=false"])
    out = run_inproc(s, tmp_path / "a", progress=False)
    assert 0.0 < out["coverage_sensed"] < 1.0
    assert out["packet_bytes_mean"] == pytest.approx(143.0, abs=6.0)  # 139-byte maps + the 4-byte CRC
    s = load_scenario("scenarios/paper_obstacles_sensing.toml", ["duration_s=1.0", "run.record_packets=false",
                                                                 "agent.relay=true"])
    relay = run_inproc(s, tmp_path / "b", progress=False)
    # four relayed states of about 130 bytes each (after the first tick) and the sender's u_max
    assert out["packet_bytes_mean"] + 400.0 < relay["packet_bytes_mean"] < out["packet_bytes_mean"] + 4 * 150 + 16
