"""The progress display: a terminal line, a notebook line redrawn in place, a log."""

import io

import numpy as np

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
