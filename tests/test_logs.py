"""Progress logging (relight.logs): counts, throttling, the closing line, and the stages' logs."""

from __future__ import annotations

import logging
import re
import threading
from pathlib import Path

import pytest

from relight.logs import Progress, configure, format_duration, progress


class FakeClock:
    """A clock that moves only when told to."""

    def __init__(self, start: float = 100.0) -> None:
        self.now = start

    def __call__(self) -> float:
        return self.now

    def tick(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture
def logger() -> logging.Logger:
    return logging.getLogger("relight.test_logs")


def messages(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "relight.test_logs"]


class TestFormatDuration:
    @pytest.mark.parametrize(
        ("seconds", "text"),
        [
            (0.0, "0.0 s"),
            (0.44, "0.4 s"),
            (9.94, "9.9 s"),
            (12.4, "12 s"),
            (59.4, "59 s"),
            (60.0, "1 min 00 s"),
            (245.0, "4 min 05 s"),
            (3600.0, "1 h 00 min"),
            (7380.0, "2 h 03 min"),
        ],
    )
    def test_values(self, seconds, text):
        assert format_duration(seconds) == text

    @pytest.mark.parametrize("seconds", [-1.0, float("inf"), float("nan")])
    def test_unknown(self, seconds):
        assert format_duration(seconds) == "?"


class TestProgress:
    def test_throttled_by_time(self, logger, caplog):
        clock = FakeClock()
        with caplog.at_level(logging.INFO, logger="relight.test_logs"):
            counter = Progress(
                10, "stage", unit="items", every_seconds=5, logger=logger, clock=clock
            )
            for _ in range(4):  # 4 items in 4 s: no line yet
                clock.tick(1.0)
                counter.advance()
            assert messages(caplog) == []
            clock.tick(1.0)
            counter.advance()  # 5 s since the start: a line
            clock.tick(1.0)
            counter.advance()  # 1 s since that line: none
        lines = messages(caplog)
        assert lines == ["stage: 5/10 items (50.0 %), 5.0 s elapsed, eta 5.0 s"]

    def test_eta_from_the_rate(self, logger, caplog):
        clock = FakeClock()
        with caplog.at_level(logging.INFO, logger="relight.test_logs"):
            counter = Progress(100, "stage", every_seconds=0, logger=logger, clock=clock)
            clock.tick(30.0)
            counter.advance(25)  # 25 in 30 s: 75 more take 90 s
        assert counter.eta() == pytest.approx(90.0)
        assert messages(caplog) == ["stage: 25/100 (25.0 %), 30 s elapsed, eta 1 min 30 s"]

    def test_last_item_always_logged_once(self, logger, caplog):
        clock = FakeClock()
        with caplog.at_level(logging.INFO, logger="relight.test_logs"):
            with Progress(3, "stage", every_seconds=60, logger=logger, clock=clock) as counter:
                for _ in range(3):
                    clock.tick(0.5)
                    counter.advance()
        assert messages(caplog) == ["stage: 3/3 (100.0 %) done in 1.5 s"]
        assert counter.lines == 1

    def test_stopped_early(self, logger, caplog):
        clock = FakeClock()
        with caplog.at_level(logging.INFO, logger="relight.test_logs"):
            with Progress(10, "stage", logger=logger, clock=clock) as counter:
                clock.tick(2.0)
                counter.advance(4)
        assert messages(caplog) == ["stage: 4/10 (40.0 %) stopped after 2.0 s"]

    def test_total_zero(self, logger, caplog):
        with caplog.at_level(logging.INFO, logger="relight.test_logs"):
            with Progress(0, "stage", logger=logger, clock=FakeClock()):
                pass
        assert messages(caplog) == ["stage: 0/0 (100.0 %) done in 0.0 s"]

    def test_unknown_total(self, logger, caplog):
        clock = FakeClock()
        with caplog.at_level(logging.INFO, logger="relight.test_logs"):
            with Progress(
                None, "stage", unit="rows", every_seconds=1, logger=logger, clock=clock
            ) as c:
                clock.tick(1.0)
                c.advance(7)
                assert c.eta() is None
        assert messages(caplog) == ["stage: 7 rows, 1.0 s elapsed", "stage: 7 rows done in 1.0 s"]

    def test_detail_ends_the_line(self, logger, caplog):
        with caplog.at_level(logging.INFO, logger="relight.test_logs"):
            counter = Progress(2, "stage", every_seconds=0, logger=logger, clock=FakeClock())
            counter.advance(detail="a.png")
        assert messages(caplog)[0].endswith("(a.png)")

    def test_counts_from_threads(self, logger):
        counter = Progress(8000, "stage", every_seconds=0, logger=logger)

        def work() -> None:
            for _ in range(1000):
                counter.advance()

        threads = [threading.Thread(target=work) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        counter.close()
        assert counter.count == 8000

    @pytest.mark.parametrize("total", [-1, 2.5, True, "3"])
    def test_bad_total(self, total):
        with pytest.raises(ValueError, match="total="):
            Progress(total, "stage")

    def test_bad_interval(self):
        with pytest.raises(ValueError, match="every_seconds="):
            Progress(3, "stage", every_seconds=-1)

    def test_bar_is_tqdm_on_request(self, logger, capsys):
        with Progress(4, "barred", logger=logger, bar=True) as counter:
            counter.advance(4)
        assert "barred" in capsys.readouterr().err

    def test_no_bar_by_default(self, logger, capsys, monkeypatch):
        monkeypatch.delenv("RELIGHT_PROGRESS_BAR", raising=False)
        with Progress(4, "plain", logger=logger) as counter:
            counter.advance(4)
        assert "plain" not in capsys.readouterr().err


class TestProgressIterator:
    def test_yields_every_item_and_counts(self, logger, caplog):
        clock = FakeClock()
        with caplog.at_level(logging.INFO, logger="relight.test_logs"):
            items = list(progress(range(5), what="loop", logger=logger, clock=clock))
        assert items == [0, 1, 2, 3, 4]
        assert messages(caplog) == ["loop: 5/5 (100.0 %) done in 0.0 s"]

    def test_generator_without_len(self, logger, caplog):
        clock = FakeClock()

        def slow():
            for k in range(4):
                clock.tick(2.0)
                yield k

        with caplog.at_level(logging.INFO, logger="relight.test_logs"):
            assert (
                sum(progress(slow(), what="gen", every_seconds=3, logger=logger, clock=clock)) == 6
            )
        # Items finish at 2, 4, 6, 8 s (when the next is asked for); lines at >= 3 s apart.
        assert messages(caplog) == [
            "gen: 2, 4.0 s elapsed",
            "gen: 4, 8.0 s elapsed",
            "gen: 4 done in 8.0 s",
        ]

    def test_explicit_total_for_a_generator(self, logger, caplog):
        with caplog.at_level(logging.INFO, logger="relight.test_logs"):
            list(progress((k for k in range(3)), 3, "gen", logger=logger, clock=FakeClock()))
        assert messages(caplog) == ["gen: 3/3 (100.0 %) done in 0.0 s"]

    def test_empty(self, logger, caplog):
        with caplog.at_level(logging.INFO, logger="relight.test_logs"):
            assert list(progress([], what="none", logger=logger, clock=FakeClock())) == []
        assert messages(caplog) == ["none: 0/0 (100.0 %) done in 0.0 s"]

    def test_break_logs_where_it_stopped(self, logger, caplog):
        with caplog.at_level(logging.INFO, logger="relight.test_logs"):
            gen = progress(range(10), what="loop", logger=logger, clock=FakeClock())
            for k in gen:
                if k == 2:
                    break
            gen.close()
        assert messages(caplog) == ["loop: 2/10 (20.0 %) stopped after 0.0 s"]


class TestConfigureWritesProgress:
    def test_lines_reach_the_log_file(self, tmp_path):
        log_file = tmp_path / "logs" / "stage.log"
        configure(log_file)
        try:
            child = logging.getLogger("relight.stage")
            list(progress(range(3), what="stage", unit="items", logger=child))
        finally:
            for handler in list(logging.getLogger("relight").handlers):
                handler.close()
                logging.getLogger("relight").removeHandler(handler)
        assert re.search(
            r"INFO relight\.stage: stage: 3/3 items \(100\.0 %\) done in", log_file.read_text()
        )


DONE = r"(\d+)/(\d+) {unit} \(100\.0 %\) done in [\d.]+ s"


@pytest.mark.slow
@pytest.mark.xdist_group("tiny")
class TestStageLogs:
    """The tiny run's logs carry the stages' progress lines."""

    def test_visibility_counts_every_vertex(self, tiny_run: Path):
        text = (tiny_run / "results/tiny/logs/visibility.log").read_text()
        m = re.search(r"visibility: " + DONE.format(unit="vertices"), text)
        assert m, text
        assert m.group(1) == m.group(2) and int(m.group(2)) > 0

    def test_transport_counts_every_sample(self, tiny_run: Path):
        text = (tiny_run / "results/tiny/logs/transport.log").read_text()
        m = re.search(r"transport: " + DONE.format(unit="samples"), text)
        assert m, text
        assert m.group(1) == m.group(2) and int(m.group(2)) > 0

    def test_synthesize_counts_the_photos(self, tiny_run: Path):
        text = (tiny_run / "results/tiny/logs/synthesize.log").read_text()
        photos = list((tiny_run / "results/tiny/synthetic/photos").glob("*.png"))
        m = re.search(r"render synthetic/photos: " + DONE.format(unit="photos"), text)
        assert m, text
        assert int(m.group(2)) == len(photos)

    def test_samples_gather_counts_the_photos(self, tiny_run: Path):
        text = (tiny_run / "results/tiny/logs/samples.log").read_text()
        per_photo = list((tiny_run / "results/tiny/samples/per_photo").glob("*.npz"))
        m = re.search(r"samples gather: " + DONE.format(unit="photos"), text)
        assert m, text
        assert int(m.group(2)) == len(per_photo)
