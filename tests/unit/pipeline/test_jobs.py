"""The pipeline's job runner writes each command's output to the stage log under a header naming when it started and
what ran; a stage run again appends, so the last header is the last run's."""

from __future__ import annotations

import re
import sys
from datetime import UTC, datetime

import pytest

from lerobot_rl2.pipeline.jobs import run_commands

HEADER = re.compile(r"^# started (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) UTC$")


@pytest.mark.parametrize("jobs", [1, 2])
def test_each_command_gets_its_start_time_and_command_line_and_a_rerun_appends(tmp_path, jobs):
    log = tmp_path / "logs" / "stage.log"
    log.parent.mkdir()
    say = [[sys.executable, "-c", f"print('out {i}')"] for i in range(2)]
    before = datetime.now(UTC).replace(microsecond=0, tzinfo=None)
    run_commands(say, jobs, log, env={}, what="stage 'x'")
    run_commands(say[:1], jobs, log, env={}, what="stage 'x'")
    lines = log.read_text().splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith("# started")]
    assert len(starts) == 3  # two commands, then the rerun's one, in the order given
    for i, argv in zip(starts, [*say, say[0]]):
        started = datetime.strptime(HEADER.match(lines[i]).group(1), "%Y-%m-%d %H:%M:%S")
        assert before <= started <= datetime.now(UTC).replace(tzinfo=None)
        assert lines[i + 1].startswith(f"$ {sys.executable.rsplit('/', 1)[-1]} -c ")
        assert lines[i + 2] == f"out {argv[2][-3]}"
    assert not list(log.parent.glob("*.part*.log"))  # the parts of side-by-side runs are merged and removed


def test_runs_written_to_the_log_before_they_start_say_they_were_queued():
    from lerobot_rl2.pipeline.jobs import log_header

    head = log_header(["lerobot-eval", "--output_dir=a b"], "queued").splitlines()
    assert head[0] == "" and re.fullmatch(r"# queued \d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC", head[1])
    assert head[2] == "$ lerobot-eval '--output_dir=a b'"
