"""Every command shown in README.md and docs/*.md runs, on tiny budgets, so that the docs cannot drift.

A command is an indented code line that starts with ``crop-verify``, ``python -m crop_verify`` or ``python
examples/``. The commands of one document run in order in one folder (a later one reads what an earlier one wrote),
beside links to the checkout's models, properties, examples and experiments, through the Python running the tests.
Templates (a placeholder in capitals such as MODEL or NET.onnx, ``...``, ``[--option]``) are not run; budgets are
cut (``BUDGETS``), the paper's experiment becomes a one-run config (``_tiny_config``), and commands that need
``../shared``, Ray, a Ray cluster or stable-baselines3 are skipped when those are missing, with the commands that
read what a skipped one writes.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
STARTS = ("crop-verify ", "python -m crop_verify ", "python examples/")
LINKED = ("models", "properties", "examples", "experiments")
TINY_TRAIN = "--steps 1024 --num-envs 4 --num-steps 64"  # four updates: a few collisions, so CROP collects
BUDGETS = (  # (pattern, replacement): the same commands on budgets of seconds
    (r"--time-limit [\d.]+", "--time-limit 0.5"),
    (r"--total-time [\d.]+", "--total-time 1"),
    (r"--timeout [\d.]+", "--timeout 10"),
    (r"--episodes \d+", "--episodes 1"),
    (r"--jobs \d+", "--jobs 1"),
    (r" --sweep \S+", ""),  # the pilot sweep's runs are not made here
    (r"experiments/paper\.toml", "tiny.toml"),
    (r"(?<=\s)/shared/", "shared-fs/"),  # a cluster's shared file system: a folder here
)
EXAMPLE_BUDGETS = {  # an example's own defaults (seconds of verification, episodes) cut to seconds in all
    "examples/sb3_train_verify.py": ("--time-limit 0.5", "--episodes 1"),
    "examples/sb3_crop.py": ("--total-time 1",),
}
PLACEHOLDER = re.compile(r"(?<![\w/.-])[A-Z][A-Z_]{2,}(?![a-z])|\.\.\.|\[-")


def _commands(doc: Path) -> list[str]:
    """The runnable commands of ``doc``, comments cut, in order."""
    commands, lines = [], iter(doc.read_text(encoding="utf-8").splitlines())
    for line in lines:
        text = line.strip()
        if line.startswith("    ") and text.startswith(STARTS):
            while text.endswith("\\"):  # a command continued on the next line
                text = text[:-1].rstrip() + " " + next(lines, "").strip()
            command = re.sub(r"\s+#\s.*$", "", text)
            if not PLACEHOLDER.search(command):
                commands.append(command)
    return commands


def _budgeted(command: str) -> str:
    for pattern, replacement in BUDGETS:
        command = re.sub(pattern, replacement, command)
    steps = TINY_TRAIN if command.split()[:2] == ["crop-verify", "train"] else "--steps 64"
    command = re.sub(r"--steps [\d_]+", steps, command)
    words = command.split()
    if words[0] == "python" and words[1] in EXAMPLE_BUDGETS:
        command += "".join(f" {option}" for option in EXAMPLE_BUDGETS[words[1]] if option.split()[0] not in words)
    if words[0] == "crop-verify" and words[1].endswith(".onnx") and "--time-limit" not in words:
        command += " --time-limit 0.5"  # the verifier's default is 60 s per property
    return command


def _tiny_config(path: Path) -> None:
    """experiments/paper.toml cut to one ppo_crop run on FixedObstacles-v1 of seconds, verified and evaluated."""
    paper = tomllib.loads((REPO / "experiments" / "paper.toml").read_text())
    verification = {**paper["verification"], "time_limit": 0.5, "samples": 200, "also": []}
    evaluation = {**paper["evaluation"], "episodes": 1}
    path.write_text("\n".join([
        'name = "tiny"', 'methods = ["ppo_crop"]', 'envs = ["crop_verify/FixedObstacles-v1"]', "seeds = 1",
        "steps = 1024", "[train_options]", "num_envs = 4", "num_steps = 64",
        "[verification]", *(f"{k} = {_toml(v)}" for k, v in verification.items()),
        "[evaluation]", *(f"{k} = {_toml(v)}" for k, v in evaluation.items())]) + "\n")


def _toml(value: object) -> str:
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return str(value).lower() if isinstance(value, bool) else str(value)


def _why_skipped(command: str) -> str | None:
    if "../shared" in command and not (REPO.parent / "shared").is_dir():
        return "needs ../shared"
    if "--address" in command:
        return "needs a Ray cluster"
    if "--backend ray" in command and importlib.util.find_spec("ray") is None:
        return "needs ray"
    if command.startswith("python examples/sb3") and importlib.util.find_spec("stable_baselines3") is None:
        return "needs stable-baselines3"
    return None


def _workspace(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """A folder with the checkout's data linked in, and an environment whose ``crop-verify`` and ``python`` are
    the Python running the tests with this checkout first on its path."""
    work, bin_dir = tmp_path / "work", tmp_path / "bin"
    work.mkdir()
    bin_dir.mkdir()
    for name in LINKED:
        (work / name).symlink_to(REPO / name)
    if (REPO.parent / "shared").is_dir():
        (tmp_path / "shared").symlink_to(REPO.parent / "shared")
    for name, line in (("crop-verify", f'exec "{sys.executable}" -m crop_verify "$@"'),
                       ("python", f'exec "{sys.executable}" "$@"')):
        (bin_dir / name).write_text(f"#!/bin/sh\n{line}\n")
        (bin_dir / name).chmod(0o755)
    _tiny_config(work / "tiny.toml")
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
           "PYTHONPATH": os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
    return work, env


def test_commands_are_found_and_templates_left_out():
    readme = _commands(REPO / "README.md")
    assert readme and all(c.startswith(STARTS) for c in readme)
    assert not PLACEHOLDER.search("crop-verify models/ppo_crop_fixed.onnx hardcoded --time-limit 5")
    assert all("\\" not in c for doc in DOCS for c in _commands(doc))  # continued lines are joined
    assert all(PLACEHOLDER.search(t) for t in ("crop-verify MODEL PROPS", "crop-verify vnncomp run NET.onnx x",
                                               "crop-verify train ... --resume", "evaluate p --env e [--json PATH]"))
    assert _budgeted("crop-verify train --env e --steps 150000 --out r") == \
        f"crop-verify train --env e {TINY_TRAIN} --out r"
    assert _budgeted("crop-verify m.onnx hardcoded") == "crop-verify m.onnx hardcoded --time-limit 0.5"
    assert _budgeted("python examples/sb3_train_verify.py --episodes 3 --out r") == \
        "python examples/sb3_train_verify.py --episodes 1 --out r --time-limit 0.5"
    assert _budgeted("crop-verify report runs/paper --out r --sweep s") == "crop-verify report runs/paper --out r"


SHOWING = [doc for doc in DOCS if _commands(doc)]


@pytest.mark.slow
@pytest.mark.parametrize("doc", SHOWING, ids=[d.name for d in SHOWING])
def test_every_command_in_the_docs_runs(doc, tmp_path):
    work, env = _workspace(tmp_path)
    unwritten: list[str] = []  # the --out folders of skipped commands: a later command reading one is skipped too
    for command in _commands(doc):
        if _why_skipped(command) or any(out in command for out in unwritten):
            unwritten += re.findall(r"--out (\S+)", command)
            continue
        run = subprocess.run(["bash", "-c", _budgeted(command)], cwd=work, env=env, capture_output=True, text=True,
                             timeout=300, stdin=subprocess.DEVNULL)
        assert run.returncode == 0, f"{doc.name}: `{command}` exited {run.returncode}:\n{run.stderr[-2000:]}"
        assert "Traceback" not in run.stderr, f"{doc.name}: `{command}`:\n{run.stderr[-2000:]}"
