"""CLI conventions for scripts and people: --json failures are JSON too, --help shows flags as flags and lists
choices, shell completion is offered, summaries share field names."""

import json
import re
from pathlib import Path

import pytest

from tests.helpers import langsurf

COMMANDS = ["synth", "colmap", "extract-hcam", "fit-autoencoder", "train", "render", "query", "info", "models"]


@pytest.mark.parametrize("args,message", [
    (["info", "nope.h5", "--json"], "nope.h5: file not found"),  # a LangsurfError
    (["info", "--bogus", "--json"], "No such option: --bogus"),  # an option click refuses
    (["train", "--stage", "x", "--json"], "Invalid value for '--stage'"),
])
def test_json_failures_end_with_a_json_line(tmp_path: Path, monkeypatch, capsys, args: list[str], message: str) -> None:
    monkeypatch.chdir(tmp_path)
    code, out, err = langsurf(monkeypatch, capsys, *args)
    assert code == 2
    last = json.loads(out.strip().splitlines()[-1])
    assert last["exit_code"] == 2 and message in last["error"]
    assert message in err  # people still read it on stderr
    code, out, _ = langsurf(monkeypatch, capsys, *[a for a in args if a != "--json"])
    assert code == 2 and out == ""


def test_help_shows_flags_as_flags_and_lists_choices(monkeypatch, capsys) -> None:
    texts = {c: langsurf(monkeypatch, capsys, c, "--help")[1] for c in COMMANDS}
    for command, text in texts.items():
        assert "<bool>" not in text, command
        assert re.search(r"^\s+--json\s{2,}", text, re.M) or command in ("synth", "models"), command
    assert "--force " in texts["colmap"] and "--single-camera / --per-image-camera" in texts["colmap"]
    assert "<black|white>" in texts["train"] and "<every8|none>" in texts["train"]
    assert "<auto|cpu|torch|gsplat>" in texts["train"] and "<auto|photos|colmap|transforms|strecha>" in texts["colmap"]


def test_shell_completion_is_offered(monkeypatch, capsys) -> None:
    text = langsurf(monkeypatch, capsys, "--help")[1]
    assert "--install-completion" in text and "--show-completion" in text


def test_up_to_date_is_a_boolean_in_every_summary() -> None:
    """Every command that can skip its work says so with the same boolean field (not a sentence)."""
    root = Path(__file__).resolve().parents[1] / "langsurf" / "cli"
    for name in ("colmap", "extract_hcam", "fit_autoencoder", "train"):
        source = (root / f"{name}.py").read_text()
        assert re.search(r'"up_to_date": \w+\.up_to_date', source), name
        assert '"status"' not in source, name
