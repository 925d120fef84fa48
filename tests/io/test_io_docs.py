"""docs/log-format.md matches the logs: the topics it says trials contain are the ones the
sample logs hold, and the CLI commands it names exist."""

from __future__ import annotations

import re
from pathlib import Path

from oio_slam.io import TrialLogReader
from oio_slam.io.log import layout

ROOT = Path(__file__).resolve().parents[2]
DOC = (ROOT / "docs" / "log-format.md").read_text(encoding="utf-8")


def _table_rows(after: str) -> list[list[str]]:
    lines = DOC[DOC.index(after) :].splitlines()[2:]
    rows = []
    for line in lines:
        if not line.startswith("|"):
            break
        rows.append([c.strip().strip("`") for c in line.strip("|").split("|")])
    return rows


def test_recorded_topics_table_matches_the_sample_logs():
    rows = _table_rows("| topic | schema | writer method | record | in the logs of |")
    sim_topics = {
        r[0]
        for r in rows
        if r[4] in ("every trial", "simulated trials", "trials that reached their end")
    }
    seen: set[str] = set()
    for path in sorted((ROOT / "data").glob("trial_isam2_*.mcap")):
        seen |= set(TrialLogReader(path).topics)
    assert seen == sim_topics
    defined = {t for t in layout._TYPED}
    not_recorded = {r[0] for r in _table_rows("| topic | schema | writer method | record |\n")}
    assert not_recorded == {"/estimator/step", "/sim/true_pose"}
    assert not (not_recorded & seen)
    assert defined == (sim_topics | not_recorded)


def test_cli_commands_named_in_the_doc_exist():
    from oio_slam.cli import build_parser

    parser = build_parser()
    for cmd in set(re.findall(r"`oio-slam ([a-z\- ]+?) [A-Z]", DOC)):
        words = cmd.split()
        args = [*words, "--help"]
        try:
            parser.parse_args(args)
        except SystemExit as e:
            assert e.code == 0, f"`oio-slam {cmd}` is not a command"
    assert "oio-slam recover" not in DOC
