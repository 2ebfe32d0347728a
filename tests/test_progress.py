"""The progress display: a terminal line, a notebook line redrawn in place, a log."""

import io

import numpy as np
import pytest

from jaxgran.progress import Progress


def _info(target=1):
    return dict(target=target, leg=np.array([0, 1]), done=np.array([False, False]),
                pressure=np.array([0.5, 1.5]), phi=np.array([0.80, 0.81]), step=7,
                iterations=np.array([120, 300]))


class _Line:
    def __init__(self):
        self.shown = []

    def update(self, text):
        self.shown.append(text)


def test_a_notebook_line_is_redrawn_in_place_and_summaries_are_printed(monkeypatch):
    import jaxgran.progress as progress

    clock = [1000.0]
    monkeypatch.setattr(progress.time, "time", lambda: clock[0])
    stream, line = io.StringIO(), _Line()
    shown = Progress(3, 2.0, stream=stream, display=line)
    shown.step(_info())
    assert len(line.shown) == 1 and stream.getvalue() == ""
    text = line.shown[0]
    assert text.startswith("cycle 1/3 [1 compress, 1 decompress] P 0.5..1.5 (P_max 2)")
    assert "its 300" in text and "elapsed" in text and "left" not in text  # no cycle yet
    shown.step(_info())              # within half a second: not redrawn again
    assert len(line.shown) == 1
    clock[0] += 60.0
    shown.cycle_done(1, "<A_n> 1e-4")
    assert stream.getvalue() == "cycle 1/3 done in 1:00: <A_n> 1e-4\n"  # the summary is kept
    clock[0] += 1.0
    shown.step(_info(target=2))
    assert len(line.shown) == 2 and line.shown[-1].endswith("~1:59 left")  # 1 min a cycle


def test_a_log_gets_a_line_every_interval_and_no_redraw_codes():
    stream = io.StringIO()
    shown = Progress(3, 2.0, stream=stream, every=1e9)
    shown.step(_info())
    shown.step(_info())
    lines = stream.getvalue().splitlines()
    assert len(lines) == 1 and "\r" not in stream.getvalue()
    assert lines[0].startswith("cycle 1/3 ")


def test_a_resumed_run_estimates_from_its_recorded_cycles_the_last_ten_of_them(monkeypatch):
    import jaxgran.progress as progress

    clock = [1000.0]
    monkeypatch.setattr(progress.time, "time", lambda: clock[0])
    line = _Line()
    # 30 recorded cycles: 20 slow early ones (1 h) and 10 of a minute; resumed in cycle 31
    shown = Progress(40, 2.0, first_cycle=30, stream=io.StringIO(), display=line,
                     past_cycle_times=[3600.0] * 20 + [60.0] * 10)
    shown.step(_info(target=31))
    # at once, from the last ten: the rest of cycle 31 and cycles 32..40, a minute each
    assert line.shown[-1].endswith("~10:00 left")
    assert Progress(3, 2.0, stream=io.StringIO(), display=_Line()).time_left(1) is None


def test_one_slow_first_cycle_does_not_set_the_estimate(monkeypatch):
    import jaxgran.progress as progress

    clock = [1000.0]
    monkeypatch.setattr(progress.time, "time", lambda: clock[0])
    line = _Line()
    # a first cycle of 1 h (compilation, compaction from the loose start), four of 2 min
    shown = Progress(10, 2.0, first_cycle=5, stream=io.StringIO(), display=line,
                     past_cycle_times=[3600.0] + [120.0] * 4)
    shown.step(_info(target=6))
    assert line.shown[-1].endswith("~10:00 left")   # cycles 6..10 at 2 min, not ~2 h


def _paced(shown, clock, chunks, costs, per_chunk=1000, n_cycles=10):
    """Members each given ``per_chunk`` evaluations a chunk of 10 s; member k finishes a
    cycle every ``costs[k]`` evaluations."""
    costs = np.asarray(costs)
    for i in range(1, chunks + 1):
        clock[0] += 10.0
        evaluations = np.full(costs.size, i * per_chunk)
        cycle = np.minimum(evaluations // costs, n_cycles)
        shown.watch(dict(cycle=cycle, evaluations=evaluations, done=cycle >= n_cycles))
    return cycle


def test_the_time_left_is_costed_member_by_member(monkeypatch):
    import jaxgran.progress as progress

    clock = [1000.0]
    monkeypatch.setattr(progress.time, "time", lambda: clock[0])
    # member 0 needs 1000 evaluations a cycle, member 1 (which avalanches) 4000; after 80 s
    # member 0 is in cycle 9 and member 1 in cycle 3, each having spent 8000
    shown = Progress(10, 2.0, stream=io.StringIO(), display=_Line())
    cycle = _paced(shown, clock, 8, [1000, 4000])
    assert list(cycle) == [8, 2]
    assert list(shown.cycle_costs()) == [1000.0, 4000.0]
    assert shown.cycle_ends[1] == {0: 0, 1: 4000, 2: 8000}
    # in turn (a CPU): 2 x 1000 + 8 x 4000 evaluations left at 200 a second
    assert shown.time_left(3) == pytest.approx(34000 / 200)
    # as a batch, every member takes each iteration: member 1's 32000 at 100 a second
    batch = Progress(10, 2.0, stream=io.StringIO(), display=_Line(), in_turn=False)
    _paced(batch, clock, 8, [1000, 4000])
    assert batch.time_left(3) == pytest.approx(32000 / 100)
    # spread over two devices, one member each: the slow one's 32000 at one device's 100
    spread = Progress(10, 2.0, stream=io.StringIO(), display=_Line(), devices=2)
    _paced(spread, clock, 8, [1000, 4000])
    assert spread.time_left(3) == pytest.approx(32000 / 100)
    # the ensemble-cycle estimate would have said 8 cycles x 40 s for any of them
    line = _Line()
    shown.display = line
    shown.step(_info(target=3))
    assert line.shown[-1].endswith("~2:50 left")


def test_a_resumed_run_costs_its_members_from_the_recorded_cycle_ends(monkeypatch):
    import jaxgran.progress as progress

    clock = [1000.0]
    monkeypatch.setattr(progress.time, "time", lambda: clock[0])
    first = Progress(10, 2.0, stream=io.StringIO(), display=_Line())
    _paced(first, clock, 8, [1000, 4000])
    saved = [sorted(ends.items()) for ends in first.cycle_ends]  # as the header keeps them
    again = Progress(10, 2.0, first_cycle=2, stream=io.StringIO(), display=_Line(),
                     past_cycle_ends=saved)
    assert again.cycle_ends == first.cycle_ends
    again.watch(dict(cycle=np.array([8, 2]), evaluations=np.array([8000, 8000]),
                     done=np.array([False, False])))
    assert again.time_left(3) is None  # one chunk: no rate yet, and no cycle time either
    clock[0] += 10.0
    again.watch(dict(cycle=np.array([9, 2]), evaluations=np.array([9000, 9000]),
                     done=np.array([False, False])))
    # member 0: 1 cycle; member 1: 8 cycles less the 1000 spent in its third, at 200 a s
    assert again.time_left(3) == pytest.approx((1000 + 31000) / 200)


def test_a_run_resumed_from_a_file_without_cycle_ends_costs_each_member_by_its_mean(
        monkeypatch):
    import jaxgran.progress as progress

    clock = [1000.0]
    monkeypatch.setattr(progress.time, "time", lambda: clock[0])
    again = Progress(10, 2.0, first_cycle=2, stream=io.StringIO(), display=_Line())
    for cycle, spent in (([8, 2], 8000), ([9, 2], 9000)):
        again.watch(dict(cycle=np.array(cycle), evaluations=np.array([spent, spent]),
                         done=np.array([False, False])))
        clock[0] += 10.0
    # the slow member is not costed at the fast one's pace: 9000 over 2.5 cycles
    assert np.isnan(again.cycle_costs()).all()
    assert again.time_left(3) == pytest.approx((9000 / 9.5 + 8 * 9000 / 2.5) / 200)
