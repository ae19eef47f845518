"""Every ``homer`` command the documentation shows parses with the real command line, and the remote one runs.

The commands are read from the ``bash`` blocks of README.md and of every ``docs/*.md`` page (line continuations joined, comments
dropped, ``VAR=value`` lines of a block and ``$HOMER_TOKEN`` expanded); ``-m homer.cli ...``
under ``accelerate`` or ``torchrun`` counts as ``homer ...``. So a flag renamed in the code
fails here until the documentation says the same. The remote evaluation that runs against real
servers is the README's own ``homer eval --remote`` line.
"""

from __future__ import annotations

import os
import re
import shlex
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
from homer.services.launcher import launch_services

from homer.cli import build_parser, main
from tests.tiny_policies import save_tiny_policies

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
TOKEN = "readme-token"
_ASSIGNMENT = re.compile(r"^([A-Z_][A-Z0-9_]*)=(\S+)$")


def readme_commands(pages: list[Path] = PAGES) -> list[list[str]]:
    """The argv (after ``homer``) of every ``homer`` command in the bash blocks of ``pages``."""
    commands = []
    blocks = [block for page in pages for block in re.findall(r"```bash\n(.*?)```", page.read_text(), re.S)]
    for block in blocks:
        variables = {"HOMER_TOKEN": TOKEN}
        for line in block.replace("\\\n", " ").splitlines():
            code = line.split("  #")[0].strip()
            if not code or code.startswith("#"):
                continue
            if match := _ASSIGNMENT.match(code):
                variables[match.group(1)] = match.group(2)
                continue
            words = shlex.split(re.sub(r"\$(\w+)", lambda m: variables.get(m.group(1), m.group(0)), code))
            for start, word in enumerate(words):
                if word == "homer":
                    commands.append(words[start + 1 :])
                    break
                if word == "homer.cli" and start > 0 and words[start - 1] == "-m":
                    commands.append(words[start + 1 :])
                    break
    return commands


def test_the_documentation_shows_the_commands_users_run() -> None:
    firsts = {argv[0] for argv in readme_commands()}
    assert {"eval", "train", "collect", "wbc", "keypoints", "up", "bench", "benchmark"} <= firsts
    readme_firsts = {argv[0] for argv in readme_commands([README])}
    assert {"eval", "train", "collect", "wbc", "keypoints", "up", "bench", "benchmark"} <= readme_firsts
    assert [argv[:2] for argv in readme_commands([README])].count(["eval", "--remote"]) == 1


def test_every_docs_page_is_read() -> None:
    names = {page.name for page in PAGES}
    assert {"README.md", "services.md", "policies.md", "evaluation.md", "results.md"} <= names


@pytest.mark.parametrize("argv", readme_commands(), ids=lambda argv: " ".join(argv)[:60])
def test_every_readme_command_parses_with_the_real_command_line(argv: list[str]) -> None:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse's error exit
        pytest.fail(f"homer {' '.join(argv)}: the command line refuses it (exit {exc.code})")
    assert callable(args.func)


@pytest.mark.slow
def test_the_readme_remote_evaluation_runs_as_written_against_real_servers(tmp_path, capsys) -> None:
    """The README's ``homer eval --remote`` line, with only the hosts (and the episode count) swapped."""
    (remote,) = [argv for argv in readme_commands([README]) if argv[:2] == ["eval", "--remote"]]
    run = save_tiny_policies(tmp_path / "run")
    with launch_services(["--policy", str(run)], token=TOKEN) as services:
        addresses = {
            "--wbc": services.address("wbc"),
            "--policy-server": services.address("policy"),
            "--keypoints": services.address("keypoints"),
            "--episodes": "1",
        }
        argv = [addresses.get(previous, word) for previous, word in zip(["", *remote], remote)]
        assert main([*argv, "--max-steps", "5", "--out", str(tmp_path / "out")]) == 0
    assert "| cube_distractor |" in capsys.readouterr().out
    assert (tmp_path / "out" / "results.json").is_file()
