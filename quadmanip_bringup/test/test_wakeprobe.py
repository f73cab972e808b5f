"""The bench's wake-up probe (quadmanip_bringup.wakeprobe): its statistics, its steal and its schedule."""
import itertools

import pytest

from quadmanip_bringup import wakeprobe as wp


def test_the_summary_gives_ranked_quantiles_and_shares_over_each_threshold():
    late = [k * 1000 for k in range(1000)]          # 0, 1, ..., 999 µs, shuffled below
    late = late[::2] + late[1::2]
    s = wp.summarize(late)
    assert s["n"] == 1000
    assert (s["p50_us"], s["p99_us"], s["p999_us"], s["max_us"]) == (500.0, 990.0, 999.0, 999.0)
    assert s["over_200us"] == pytest.approx(799 / 1000)
    assert s["over_500us"] == pytest.approx(499 / 1000)
    assert s["over_1000us"] == 0.0
    one = wp.summarize([1_500_000])
    assert one["p50_us"] == one["max_us"] == 1500.0 and one["over_1000us"] == 1.0
    with pytest.raises(ValueError, match="at least one"):
        wp.summarize([])


def test_steal_comes_from_the_cpu_line_of_proc_stat(tmp_path):
    f = tmp_path / "stat"
    f.write_text("cpu  100 0 50 800 0 0 0 50 0 0\ncpu0 1 2 3 4 5 6 7 8 9 10\n")
    a = wp.read_cpu_times(str(f))
    assert a == (50, 1000)
    f.write_text("cpu  150 0 60 1000 0 0 0 90 0 0\n")
    b = wp.read_cpu_times(str(f))
    assert wp.steal_pct(a, b) == pytest.approx(100 * 40 / 300)
    assert wp.steal_pct(a, a) is None and wp.steal_pct(None, b) is None
    assert wp.read_cpu_times(str(tmp_path / "absent")) is None
    f.write_text("intr 5\n")
    assert wp.read_cpu_times(str(f)) is None


class StepClock:
    """A perf_counter stand-in: every read advances ``step`` ns; ``jumps[k]`` more at read k."""

    def __init__(self, step: int, jumps: dict | None = None):
        self.t, self.step, self.jumps, self.reads = 0, step, jumps or {}, itertools.count()

    def __call__(self) -> int:
        self.t += self.step + self.jumps.get(next(self.reads), 0)
        return self.t


def test_polling_is_late_by_at_most_one_clock_step_and_the_deadlines_stay_absolute():
    period = 1_000_000
    late = wp.lateness(5, period, 0, clock=StepClock(1000))
    assert len(late) == 5 and all(0 <= x <= 1000 for x in late)
    # the host takes the thread away for 3.5 periods in the second period: that period is late by
    # ~2.5 periods, and the deadlines after it do not move (a periodic timer's), so the next ones
    # are late by ~1.5 and ~0.5 periods, then on time again
    clock = StepClock(1000)
    wp.lateness(1, period, 0, clock=clock)          # how many reads the first period takes
    first_reads = next(clock.reads)
    late = wp.lateness(6, period, 0, clock=StepClock(1000, {first_reads + 2: 3_500_000}))
    assert [round(x / period, 1) for x in late] == [0.0, 2.5, 1.5, 0.5, 0.0, 0.0]


@pytest.mark.parametrize("lead", [None, 300_000, 0, 2_000_000])
def test_each_way_of_waiting_reaches_every_deadline_and_is_never_early(lead):
    late = wp.lateness(20, 200_000, lead)           # 4 ms of real waiting
    assert len(late) == 20 and min(late) >= 0


def test_bad_probe_arguments_are_refused():
    with pytest.raises(ValueError, match="n >= 1"):
        wp.lateness(0, 1_000_000, None)
    with pytest.raises(ValueError, match="period_ns > 0"):
        wp.lateness(5, 0, None)


def test_the_probe_runs_every_case_with_its_steal_and_reads_as_one_line():
    samples = iter([(0, 1000), (10, 2000), (10, 2000), (10, 3000), (10, 3000), (40, 4000)])
    p = wp.probe(0.005, period_ns=1_000_000, lead_ns=300_000, cpu_times=lambda: next(samples))
    assert (p["period_us"], p["lead_us"], p["duration_s"]) == (1000.0, 300.0, 0.005)
    for case in wp.CASES:
        assert p[case]["n"] == 5 and p[case]["max_us"] >= p[case]["p50_us"] >= 0
    assert [p[c]["steal_pct"] for c in wp.CASES] == [1.0, 0.0, 3.0]
    line = wp.describe(p)
    assert line.startswith("Wake-up probe (0.005 s of 1000 µs periods each")
    assert "sleep: p50" in line and "lead (from 300 µs before)" in line and "spin: p50" in line
    assert "steal 3.00 %" in line
    assert wp.describe(p, "after the runs").startswith("Wake-up probe after the runs (0.005 s of")
