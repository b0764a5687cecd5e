"""Every command line the README prints runs as printed (with --help where the real run
is long), so the README cannot drift from the executables again."""
from __future__ import annotations

import re
import shlex
import subprocess
from pathlib import Path

import pytest

from ros_helpers import sourced_env

REPO = Path(__file__).resolve().parents[1]
TOOLS = ("record_scenes", "bag2data", "train", "evaluate", "benchmark", "predictor")


def readme_commands() -> list[str]:
    """The command lines of the README's bash blocks: comments dropped, continued lines joined."""
    text = (REPO / "README.md").read_text()
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        pending = ""
        for line in block.splitlines():
            pending += line.rstrip("\\").rstrip() + " " if line.rstrip().endswith("\\") else line
            if line.rstrip().endswith("\\") or pending.count('"') % 2:
                pending += "" if line.rstrip().endswith("\\") else "\n"
                continue
            command = re.sub(r"\s+#\s.*$", "", pending).strip()
            pending = ""
            if command and not command.startswith("#"):
                commands.append(command)
    return commands


def how_to_check(command: str) -> tuple[str, str]:
    """(kind, shell line to run) for one README command."""
    words = shlex.split(command.replace("\n", " "))
    while words and re.match(r"^[A-Z_]+=", words[0]):       # VAR=value prefixes
        words = words[1:]
    head = words[0]
    if head == "make":
        return "make", ""
    if head in ("cd", "pip", "colcon", "git") or command.startswith("cd ~/ros2_ws"):
        return "workspace", ""          # a user's ROS 2 workspace, not this checkout
    if head == "ros2" and words[1:3][0] == "run":
        exe = words[3]
        return "tool", f"install/tie_ros/lib/tie_ros/{exe} --help"
    if head.startswith("scripts/"):
        return "script", f"bash -n {head}"
    if head in TOOLS or (head == "torchrun") or command.startswith(". .venv/bin/activate"):
        command = re.sub(r"\s*>\s*\S+", "", command)          # no file written by the check
        return "tool", f"{command} --help" if head != "." else command
    if head == ".venv/bin/python" and words[1] == "-c":
        return "python", f".venv/bin/python -c {shlex.quote('import ast, sys; ast.parse(sys.argv[1])')} " \
                         f"{shlex.quote(words[2])}"
    if head in (".venv/bin/python", "python") and words[1] == "-m":
        if "--check" in words:       # a check changes nothing and is quick: run as printed
            return "tool", command
        return "tool", f"{head} -m {words[2]} --help"
    if head.startswith("install/tie_ros/lib/tie_ros/"):
        return "tool", f"{head} --help"
    return "unknown", command


COMMANDS = readme_commands()


def test_the_readme_starts_with_the_two_fresh_machine_commands():
    assert COMMANDS[:2] == ["make demo", "make test"]


@pytest.mark.parametrize("command", COMMANDS)
def test_readme_command_runs(command):
    kind, line = how_to_check(command)
    assert kind != "unknown", f"the README test does not know how to run: {command}"
    if kind == "make":
        target = command.split()[1]
        assert re.search(rf"^{target}:", (REPO / "Makefile").read_text(), flags=re.M), target
        return
    if kind == "workspace":
        for path in re.findall(r"src/tie_ros/(\S+)", command):   # files it names exist here
            assert (REPO / path).exists(), path
        return
    script = f". .venv/bin/activate && source install/setup.bash && {line}"
    done = subprocess.run(["bash", "-c", script], cwd=REPO, env=sourced_env(), capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, f"{line}\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
    assert "Traceback" not in done.stderr, done.stderr[-2000:]


@pytest.mark.parametrize("page", ["README.md", "docs/history.md"])
def test_every_file_the_manual_names_exists(page):
    """The README (and the history it links) point to files for what they no longer say themselves."""
    text = (REPO / page).read_text()   # paths from the checkout's root, not src/tie_ros/... or topics
    named = set(re.findall(r"(?<![/\w])((?:docs|scripts|config|tie_ros)/[\w./-]*\w)", text))
    missing = sorted(n for n in named if not (REPO / n).exists())
    assert missing == []
    assert page != "README.md" or "docs/history.md" in named
