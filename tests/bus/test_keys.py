import pytest

from bus.keys import RunKeys, check_agent_id, check_run_id, parse_id


def test_keys_of_a_run():
    k = RunKeys("exp3-seed0")
    assert k.obs(3) == "auvswarm/v1/exp3-seed0/obs/3"
    assert k.cmd(0) == "auvswarm/v1/exp3-seed0/cmd/0"
    assert k.pkt(2) == "auvswarm/v1/exp3-seed0/pkt/2"
    assert k.hello(3) == "auvswarm/v1/exp3-seed0/ctl/hello/3"
    assert k.bye(3) == "auvswarm/v1/exp3-seed0/ctl/bye/3"
    assert k.start == "auvswarm/v1/exp3-seed0/ctl/start"
    assert k.stop == "auvswarm/v1/exp3-seed0/ctl/stop"
    assert k.config == "auvswarm/v1/exp3-seed0/config"
    assert k.alive(4) == "auvswarm/v1/exp3-seed0/alive/4"
    assert k.alive_world == "auvswarm/v1/exp3-seed0/alive/world"
    assert k.all == "auvswarm/v1/exp3-seed0/**"
    assert (k.obs_all, k.cmd_all, k.ctl_all, k.alive_all) == (
        "auvswarm/v1/exp3-seed0/obs/*", "auvswarm/v1/exp3-seed0/cmd/*",
        "auvswarm/v1/exp3-seed0/ctl/**", "auvswarm/v1/exp3-seed0/alive/*")


@pytest.mark.parametrize("run", ["", "a/b", "*", "**", "a*", "$x", "a b", "-x", ".x", "é",
                                 "a?", "a#", "x" * 65, 3, None])
def test_bad_run_ids_are_rejected_naming_the_value(run):
    with pytest.raises(ValueError) as info:
        RunKeys(run)
    assert str(info.value) == (
        f"run id: expected 1-64 chars matching [A-Za-z0-9][A-Za-z0-9_.-]{{0,63}}, found {run!r}")


@pytest.mark.parametrize("run", ["a", "0", "exp3-seed0", "R_1.2", "x" * 64])
def test_good_run_ids(run):
    assert check_run_id(run) == run


@pytest.mark.parametrize("agent", [-1, 65536, True, 1.0, "3", None])
def test_bad_agent_ids(agent):
    with pytest.raises(ValueError, match=r"^agent id: expected int in 0 \.\. 65535, found "):
        RunKeys("r").obs(agent)
    with pytest.raises(ValueError):
        check_agent_id(agent)


def test_parse_id():
    k = RunKeys("r")
    assert parse_id(k.cmd(12)) == 12
    assert parse_id(k.alive_world) is None
    assert parse_id("auvswarm/v1/r/cmd/012") is None
    assert parse_id("auvswarm/v1/r/cmd/99999") is None
    assert parse_id("auvswarm/v1/r/cmd/٣") is None
