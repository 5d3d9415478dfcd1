"""The summary that closes every command: a table for people, one JSON object with --json."""

import json

from langsurf.cli.common import print_summary


def test_unknown_values_read_unknown_in_the_table_and_null_in_json(capsys) -> None:
    summary = {"points": 3600, "mean_reprojection_error": float("nan"), "seconds": 0.123456}
    print_summary("langsurf colmap", summary, as_json=False)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "langsurf colmap"
    assert lines[2].split() == ["mean", "reprojection", "error", "unknown"]
    assert lines[3].split() == ["seconds", "0.1235"]
    print_summary("langsurf colmap", summary, as_json=True)
    assert json.loads(capsys.readouterr().out) == {"points": 3600, "mean_reprojection_error": None, "seconds": 0.123456}
