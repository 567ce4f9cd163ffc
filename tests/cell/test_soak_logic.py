"""The pure parts of `pickcell soak` (agent/cell/soak.py): the fault schedule, the soak's config, the
memory/fd growth figures and the verdict. No processes are started here."""

from __future__ import annotations

import tomllib
from collections import Counter

import pytest

from agent.cell import soak as S
from agent.cell.sim import DEFAULT_CONFIG
from schemas.config import parse_config

# ----------------------------------------------------------------------------- schedule


def test_schedule_is_deterministic_for_a_seed_and_differs_between_seeds():
    a, b = S.schedule(3, 200), S.schedule(3, 200)
    assert a == b
    assert S.schedule(4, 200) != a
    assert S.schedule(3, 200, cell_index=1) != a  # each cell has its own draw


def test_a_20_delivery_run_hits_every_kind_exactly_once():
    for seed in range(10):
        faults = S.schedule(seed, 20)
        assert len(faults) == len(S.FAULT_KINDS) == 11
        assert Counter(f.kind for f in faults) == Counter(S.FAULT_KINDS)
        assert all(1 <= f.delivery <= 17 for f in faults)  # the last two deliveries see the aftermath


def test_a_500_delivery_run_hits_a_quarter_covering_every_kind():
    faults = S.schedule(1, 500)
    assert len(faults) == 125
    assert set(f.kind for f in faults) == set(S.FAULT_KINDS)
    idx = [f.delivery for f in faults]
    assert idx == sorted(set(idx)), "one fault per delivery, in order"
    assert min(idx) >= 1 and max(idx) < 450, "never the first delivery, nor the last 10 %"
    for f in faults:
        assert f.at in S.TRIGGERS[f.kind]
        assert 0.0 <= f.params["delay_s"] <= 0.8
        if f.at == "idle" or f.kind == "gripper_empty":
            assert f.params["delay_s"] == 0.0
    by_kind = {f.kind: f.params for f in faults}
    assert 0.5 <= by_kind["router_restart"]["outage_s"] <= 3.0
    assert 0.2 <= by_kind["pstop_mid_move"]["fraction"] <= 0.8
    assert 0.5 <= by_kind["estop"]["hold_s"] <= 2.0
    assert 1.5 <= by_kind["camera_unplug"]["duration_s"] <= 4.0
    assert 2.0 <= by_kind["slow_moves"]["factor"] <= 4.0


@pytest.mark.parametrize(("n", "kinds", "rate", "expected"), [
    (1, 11, 0.25, 0),  # nothing to hit but the first delivery
    (2, 11, 0.25, 0),  # ... and the last
    (3, 11, 0.5, 1),
    (20, 11, 0.0, 0),  # no faults asked for
    (20, 11, 0.25, 11),  # the coverage floor: every kind once (11 <= 55 % of 20)
    (10, 11, 0.25, 5),  # the floor is capped at 55 % of the run
    (500, 11, 0.25, 125),
    (20, 2, 0.25, 5),
    (20, 11, 1.0, 17),  # everything but the first delivery and the last two
    (20, 0, 0.5, 0),
])
def test_hit_count(n, kinds, rate, expected):
    assert S.hit_count(n, kinds, rate) == expected


def test_schedule_draws_only_the_kinds_asked_for():
    faults = S.schedule(5, 100, kinds=("estop", "door_stuck"), rate=0.3)
    assert len(faults) == 30
    assert {f.kind for f in faults} == {"estop", "door_stuck"}
    assert S.schedule(5, 100, kinds=(), rate=0.3) == []
    with pytest.raises(ValueError, match="unknown fault kind"):
        S.schedule(5, 100, kinds=("meteor",))


def test_describe_names_the_fault_and_its_moment():
    f = S.ScheduledFault(4, "estop", "picking", {"delay_s": 0.25, "hold_s": 1.5})
    assert f.describe() == "estop at picking +0.25 s (hold_s=1.5)"
    assert S.ScheduledFault(2, "robot_kill", "idle", {"delay_s": 0.0}).describe() == "robot_kill before the drop"


# ----------------------------------------------------------------------------- config


def test_soak_config_is_fast_valid_and_keeps_comments():
    base = DEFAULT_CONFIG.read_text()
    text = S.soak_config_text(base)
    assert "# pickcell: a complete, valid configuration" in text
    data = tomllib.loads(text)
    cfg = parse_config(data, "soak.toml")
    assert cfg.mock.speed_scale == 6.0
    assert cfg.mock.door_move_s <= 0.15 and cfg.mock.clamp_s <= 0.1 and cfg.mock.cycle_s <= 0.3
    assert cfg.mill.door_timeout_s == 3.0 and cfg.sim.job_timeout_s == 60.0
    assert cfg.mock.max_events == S.MOCK_MAX_EVENTS
    faster = S.soak_config_text(base.replace("speed_scale = 1.0", "speed_scale = 8.0"))
    assert tomllib.loads(faster)["mock"]["speed_scale"] == 8.0  # a faster config stays faster


# ----------------------------------------------------------------------------- growth


def samples(values, pid=100, x0=0, fds=20):
    return [S.Sample(x0 + i, pid, v, fds) for i, v in enumerate(values)]


def test_slope_is_the_least_squares_fit():
    assert S.slope([0, 1, 2, 3], [1.0, 3.0, 5.0, 7.0]) == pytest.approx(2.0)
    assert S.slope([0, 1, 2], [4.0, 4.0, 4.0]) == 0.0
    assert S.slope([5], [1.0]) == 0.0
    assert S.slope([2, 2], [1.0, 3.0]) == 0.0


def test_a_steady_leak_grows():
    g = S.growth(samples([80.0 + 0.05 * i for i in range(101)]), 100)  # 5 MiB per 100 deliveries
    assert g["rss_judged"] and g["grows"] and g["growing"] == ["rss"]
    assert g["rss_growth_mb_per_100"] == pytest.approx(5.0, abs=1e-6)
    assert g["from_delivery"] == 10  # after the first 10 %


def test_warm_up_and_one_allocator_step_do_not_count():
    values = [6.0, 60.0, 84.0] + [84.0] * 40 + [84.4] * 58  # start-up, then one 0.4 MiB step
    g = S.growth(samples(values), 100)
    assert g["rss_judged"] and not g["grows"], g
    assert g["rss_mb_start"] == 84.0 and g["rss_mb_end"] == 84.4
    assert g["rss_growth_mb_per_100"] < S.RSS_SLOPE_MAX_MB_PER_100


def test_a_short_run_judges_fds_not_rss():
    # 20 deliveries: a 45 MiB allocator step in the window is reported, not judged ...
    g = S.growth(samples([6.0] + [200.0] * 10 + [245.0] * 10), 20)
    assert g["fds_judged"] and not g["rss_judged"] and not g["grows"]
    assert g["rss_growth_mb_per_100"] > 100
    # ... but two more fds at its end are (a session's shared-memory segments left mapped)
    ss = [S.Sample(i, 100, 84.0, 25) for i in range(20)] + [S.Sample(20, 100, 103.0, 27)]
    g = S.growth(ss, 20)
    assert g["grows"] and g["growing"] == ["fds"] and (g["fds_start"], g["fds_end"]) == (25, 27)


def test_fds_may_move_by_one():
    ss = [S.Sample(i, 100, 50.0, 20 + (i > 50)) for i in range(101)]
    g = S.growth(ss, 100)
    assert (g["fds_start"], g["fds_end"]) == (20, 21) and not g["grows"]


def test_a_restarted_process_is_judged_on_its_longest_own_run():
    old = samples([80.0] * 30, pid=1)
    new = samples([10.0, 70.0, 80.0] + [80.0 + 0.1 * i for i in range(68)], pid=2, x0=30)  # it leaks
    seg = S.judged_segment(old + new, 100)
    assert {s.pid for s in seg} == {2}
    assert seg[0].x == 33  # the new process's own warm-up skipped
    g = S.growth(old + new, 100)
    assert g["processes"] == 2 and g["grows"] and g["rss_judged"]
    assert g["rss_growth_mb_per_100"] == pytest.approx(10.0, abs=1e-6)


def test_too_few_samples_of_one_process_are_reported_not_judged():
    ss = [S.Sample(i, 100 + i // 6, 50.0 + i, 20 + i) for i in range(20)]  # a new pid every 6 deliveries
    g = S.growth(ss, 20)
    assert g["samples"] == 3
    assert not g["fds_judged"] and not g["rss_judged"] and not g["grows"]
    assert S.growth([], 20)["rss_mb_start"] is None


# ----------------------------------------------------------------------------- verdict


def view(i, status="loaded", fault=None, reason=None, terminal=None, journal=None, rows=1):
    terminal = (status,) if terminal is None else terminal
    return S.JobView("cell-1", f"d{i}", status, fault, reason, terminal, journal or (terminal[0] if terminal else None),
                     rows)


def clean_run(n=100):
    return [view(i) for i in range(n)]


def test_a_clean_run_holds():
    assert S.judge(clean_run(), lost=0, doubled=0, grasped_twice=0, agents={}) == []


def test_each_broken_invariant_is_named():
    jobs = clean_run()
    jobs[1] = view(1, terminal=("failed", "loaded"))
    jobs[2] = view(2, terminal=())
    jobs[3] = view(3, journal="failed")
    v = S.judge(jobs, lost=1, doubled=2, grasped_twice=3, agents={})
    text = "\n".join(v)
    assert "d1: 2 terminal states seen (failed, loaded)" in text
    assert "d2: 0 terminal states seen (none)" in text
    assert "d3: the journal says failed, the job status said loaded" in text
    assert "1 deliveries lost" in text and "2 deliveries doubled" in text and "3 parts grasped twice" in text


def test_failed_jobs_must_say_what_happened():
    jobs = clean_run()
    jobs[5] = view(5, "failed", fault="estop", reason="protective stop during lift: emergency stop (bits 0xc0)")
    jobs[6] = view(6, "failed", fault="door_stuck", reason="timeout after 3.0 s waiting for the mill door to open")
    jobs[7] = view(7, "failed", fault="router_restart", reason="anything, as long as it is said")
    assert S.judge(jobs, lost=0, doubled=0, grasped_twice=0, agents={}) == []
    jobs[5] = view(5, "failed", fault="estop", reason="move ended 3 mm short of its target")
    jobs[6] = view(6, "rejected", fault="gripper_empty", reason=None)
    v = S.judge(jobs, lost=0, doubled=0, grasped_twice=0, agents={})
    assert len(v) == 2
    assert "d5 failed (fault estop): its reason 'move ended 3 mm short of its target' does not name" in v[0]
    assert "d6 rejected (fault gripper_empty)" in v[1]


def test_99_percent_of_the_deliveries_no_fault_hit_must_load():
    jobs = clean_run(100)
    jobs[0] = view(0, "failed", reason="no detection within detection_timeout_s 10.0")
    assert S.judge(jobs, lost=0, doubled=0, grasped_twice=0, agents={}) == []  # 99 of 100
    jobs[1] = view(1, "rejected", reason="arm not ready: protective stop")
    v = S.judge(jobs, lost=0, doubled=0, grasped_twice=0, agents={})
    assert v == ["only 98 of the 100 deliveries no fault hit were loaded (< 99%)"]
    # failures hit by a fault do not count against it (but count in the pool no more either)
    jobs[1] = view(1, "rejected", fault="vision_kill", reason="no detection within detection_timeout_s 10.0")
    assert S.judge(jobs, lost=0, doubled=0, grasped_twice=0, agents={}) == [
        "only 98 of the 99 deliveries no fault hit were loaded (< 99%)"]
    jobs[0] = view(0)
    assert S.judge(jobs, lost=0, doubled=0, grasped_twice=0, agents={}) == []


def test_growing_agents_fail_the_run_but_fixtures_only_report():
    grows = {"grows": True, "growing": ["fds", "rss"], "rss_growth_mb_per_100": 19.3, "rss_mb_start": 84.0,
             "rss_mb_end": 180.0, "fds_start": 25, "fds_end": 35, "from_delivery": 50, "to_delivery": 500}
    v = S.judge(clean_run(), lost=0, doubled=0, grasped_twice=0,
                agents={"robot cell-1": dict(grows), "mock cell-1": {**grows, "in_verdict": False}})
    assert v == ["robot cell-1 keeps growing (fds and rss): RSS 19.3 MiB per 100 deliveries (84.0 -> 180.0 MiB "
                 "over deliveries 50-500), fds 25 -> 35"]


def test_soak_errors_fail_the_run():
    assert S.judge(clean_run(), lost=0, doubled=0, grasped_twice=0, agents={}, errors=["interrupted"]) == ["interrupted"]


@pytest.mark.parametrize(("fault", "reason", "ok"), [
    (None, "arm not ready: emergency stop", True),
    (None, "", False),
    (None, "   ", False),
    ("robot_kill", "interrupted: needs attention (agent restarted during picking/grip; arm retreated)", True),
    ("rtde_control_drop", "controller connection lost during lift: RTDE link lost", True),
    ("pstop_mid_move", "Protective stop during descend: safety mode 3", True),
    ("gripper_empty", "timeout after 3.0 s waiting for the mill door to open", False),
    ("slow_moves", "move timed out after 30.0 s (12 mm to go)", True),
])
def test_reason_names(fault, reason, ok):
    assert S.reason_names(fault, reason) is ok
