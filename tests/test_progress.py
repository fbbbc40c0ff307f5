"""Long jobs report progress off a terminal too (a line per interval, e.g. under nohup)."""

from __future__ import annotations

from arli.progress import track


def test_plain_lines_off_a_terminal(capsys):
    with track("ppo", 4, completed=1, interval_s=0.0, terminal=False) as bar:
        bar.update(advance=1, info="solve 0.25")
        bar.update(completed=4, info="solve 1.00")
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("[ppo] 1/4 (25%) elapsed")
    assert lines[1].startswith("[ppo] 2/4 (50%) solve 0.25 elapsed") and "eta" in lines[1]
    assert lines[-1].startswith("[ppo] 4/4 (100%) solve 1.00") and "eta" not in lines[-1]


def test_lines_are_rate_limited_and_the_last_one_always_shows(capsys):
    with track("train/bc", 100, interval_s=3600.0, terminal=False) as bar:
        for _ in range(100):
            bar.update(advance=1)
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[1] for line in lines] == ["0/100", "100/100"]


def test_disabled_prints_nothing(capsys):
    with track("x", 3, enabled=False, terminal=False) as bar:
        bar.update(completed=3)
    assert capsys.readouterr().out == ""
