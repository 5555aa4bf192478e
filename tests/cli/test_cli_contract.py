"""The command line is a contract other tools call: every command and option that README.md's
"Command line" block shows exists under that name (a rename fails here), and
``python -m tofeval.cli`` is the same program as the ``tofeval`` script."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import run

ROOT = Path(__file__).resolve().parents[2]


def readme_commands() -> list[tuple[tuple[str, ...], tuple[str, ...]]]:
    text = (ROOT / "README.md").read_text()
    block = text.split("## Command line", 1)[1].split("```", 2)[1]
    out = []
    for line in block.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line.startswith("tofeval "):
            continue
        words = line.split()[1:]
        command = tuple(w for w in words[:2] if re.fullmatch(r"[a-z][a-z-]*", w))
        command = command[:2] if command and command[0] == "calibrate" else command[:1]
        options = tuple(sorted(set(re.findall(r"(--[a-z][a-z-]*)", line))))
        out.append((command, options))
    return out


COMMANDS = readme_commands()


def test_the_readme_block_is_read():
    names = {c for c, _ in COMMANDS}
    assert {("simulate",), ("process",), ("run",), ("compare",), ("diagnose",), ("fuse",),
            ("simulate-set",), ("calibrate", "wobble"), ("calibrate", "temperature")} <= names


@pytest.mark.parametrize(("command", "options"), COMMANDS,
                         ids=[" ".join(c) or "tofeval" for c, _ in COMMANDS])
def test_every_readme_command_and_option_exists(command, options, monkeypatch, capsys):
    code, out, err = run(monkeypatch, capsys, *command, "--help")
    assert code == 0, err
    plain = re.sub(r"\x1b\[[0-9;]*m", "", out)
    for option in options:
        if option in ("--help", "--version") and not command:
            continue
        assert option in plain, f"tofeval {' '.join(command)}: {option} not in --help"


def test_module_entry_point_is_the_same_program():
    r = subprocess.run([sys.executable, "-m", "tofeval.cli", "--version"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("tofeval ")


def test_json_to_standard_output_and_the_former_names(tmp_path, monkeypatch, capsys):
    """``--json -`` writes the JSON (strict) to standard output and nothing else there; the
    former ``process --summary`` still writes the same document."""
    import json

    from cli_helpers import TINY_OPTICS

    (tmp_path / "m.toml").write_text("[camera]\n" + TINY_OPTICS + '[light]\nkind = "flood"\n',
                                     encoding="utf-8")
    frame = tmp_path / "f.npz"
    assert run(monkeypatch, capsys, "simulate", "--config", tmp_path / "m.toml", "--out",
               frame)[0] == 0
    code, out, err = run(monkeypatch, capsys, "process", frame, "--config", tmp_path / "m.toml",
                         "--out", tmp_path / "a.ply", "--json", "-")
    assert code == 0, err
    doc = json.loads(out, parse_constant=lambda c: pytest.fail(f"bare {c} in JSON"))
    assert doc["n_valid"] > 0 and "wrote" in err
    code, _, err = run(monkeypatch, capsys, "process", frame, "--config", tmp_path / "m.toml",
                       "--out", tmp_path / "b.ply", "--summary", tmp_path / "s.json")
    assert code == 0, err
    old = json.loads((tmp_path / "s.json").read_text())
    assert {k: v for k, v in old.items() if k != "frame"} == \
        {k: v for k, v in doc.items() if k != "frame"}
