"""The package as a user installs it: shipped property sets, env registration on import, fast start-up, the wheel."""

import json
import os
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import pytest
from click.testing import CliRunner

from crop_verify import cli as cli_module
from crop_verify.cli import cli
from crop_verify.experiment import EvaluationOptions, VerificationOptions, load_config
from crop_verify.properties import PropertyError, load_properties
from crop_verify.rl.config import TrainConfig
from crop_verify.shipped import (
    EXAMPLES_DIR,
    PROPERTIES_DIR,
    examples,
    property_set_path,
    property_sets,
    resolve_properties,
)

REPO = Path(__file__).resolve().parents[1]
SHIPPED = ("contact", "crop_dynamic", "crop_fixed", "hardcoded")  # at least these


def test_shipped_sets_are_package_data_and_resolve_by_bare_name(tmp_path, monkeypatch):
    assert set(SHIPPED) <= set(property_sets()) and list(property_sets()) == sorted(property_sets())
    assert PROPERTIES_DIR.is_relative_to(REPO / "crop_verify")
    monkeypatch.chdir(tmp_path)  # not the checkout: names resolve from the package
    assert resolve_properties("hardcoded") == PROPERTIES_DIR / "hardcoded.json"
    assert load_properties("hardcoded") == load_properties(PROPERTIES_DIR / "hardcoded.json")
    (tmp_path / "hardcoded").write_text("{}")  # an existing file of that name is taken as it is
    assert resolve_properties("hardcoded") == Path("hardcoded")
    with pytest.raises(PropertyError, match="not a shipped property set .*hardcoded"):
        load_properties("hardcodd")
    with pytest.raises(PropertyError, match="no such file"):
        load_properties("sub/hardcoded.json")
    with pytest.raises(ValueError, match="not a shipped"):
        property_set_path("../hardcoded")


def test_defaults_name_shipped_sets_and_work_outside_the_checkout(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for ref in (TrainConfig(env="x").hardcoded, VerificationOptions().properties, EvaluationOptions().properties):
        assert ref == "hardcoded" and load_properties(ref).input_size == 23
    for toml in (REPO / "experiments").glob("*.toml"):
        load_config(toml)  # every property set they name resolves from here too


def test_checkout_properties_folder_links_to_the_package_files():
    linked = {p.stem for p in (REPO / "properties").glob("*.json")}
    assert linked == set(property_sets())  # one source of truth: every file here is a link to a packaged set
    for name in property_sets():
        link = REPO / "properties" / f"{name}.json"
        assert link.is_symlink() and link.samefile(PROPERTIES_DIR / f"{name}.json")
    listed = subprocess.run(["git", "ls-files", "-s", "properties"], cwd=REPO, capture_output=True, text=True)
    if listed.returncode == 0 and listed.stdout:
        modes = {line.split()[-1]: line.split()[0] for line in listed.stdout.splitlines()}
        assert all(modes[f"properties/{n}.json"] == "120000" for n in SHIPPED)  # git keeps them as links
        assert all(mode == "120000" for path, mode in modes.items() if path.endswith(".json"))


def test_properties_path_command():
    runner = CliRunner()
    result = runner.invoke(cli, ["properties", "path", "hardcoded"])
    assert result.exit_code == 0 and result.output.strip() == str(PROPERTIES_DIR / "hardcoded.json")
    listing = runner.invoke(cli, ["properties", "path"])
    assert [line.split("\t")[0] for line in listing.output.splitlines()] == list(property_sets())


def test_shipped_examples_are_hardcoded_properties_as_exported_and_have_a_path_command(tmp_path):
    from crop_verify.export import export_properties

    assert examples() == ("P_back.vnnlib", "P_forward.vnnlib") and EXAMPLES_DIR.is_relative_to(REPO / "crop_verify")
    export_properties("hardcoded", "vnnlib", tmp_path)
    for name in examples():  # what `crop-verify properties export hardcoded --format vnnlib` writes, so no drift
        assert (EXAMPLES_DIR / name).read_text() == (tmp_path / name).read_text()
    runner = CliRunner()
    result = runner.invoke(cli, ["examples", "path", "P_back.vnnlib"])
    assert result.exit_code == 0 and result.output.strip() == str(EXAMPLES_DIR / "P_back.vnnlib")
    listing = runner.invoke(cli, ["examples", "path"]).output.splitlines()
    assert [line.split("\t")[0] for line in listing] == list(examples())
    assert "not a shipped example" in runner.invoke(cli, ["examples", "path", "nope"]).output


def test_properties_path_unknown_name_is_one_line(capfd):
    with pytest.raises(SystemExit) as exc:
        cli_module.main(["properties", "path", "nope"])
    err = capfd.readouterr().err
    assert exc.value.code == 2 and err.count("\n") == 1 and "hardcoded" in err


def test_properties_show_takes_a_bare_name():
    result = CliRunner().invoke(cli, ["properties", "show", "hardcoded"])
    assert result.exit_code == 0 and result.output.startswith("hardcoded: 8 properties over 23 inputs")


@pytest.mark.slow
def test_verify_takes_a_bare_name(tmp_path):
    out = tmp_path / "r.json"
    result = CliRunner().invoke(cli, [str(REPO / "models/ppo_crop_fixed.onnx"), "hardcoded", "--time-limit", "0.05",
                                      "--samples", "100", "--json", str(out)])
    assert result.exit_code == 0, result.output
    doc = json.loads(out.read_text())
    assert doc["properties_file"] == "hardcoded" and len(doc["results"]) == len(load_properties("hardcoded"))


def test_cli_choices_agree_with_the_library():
    from crop_verify import results

    # the CLI restates the renderings so that it starts without torch (bounds and branchings come from registry.py)
    assert cli_module.FORMATS == results.FORMATS


def _fresh(code: str, cwd: Path | None = None, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd or tempfile.gettempdir(), env=env,
                          capture_output=True, text=True, timeout=120)


HEAVY = ("torch", "pymunk", "onnx", "onnxruntime", "matplotlib")


@pytest.mark.slow
def test_import_registers_the_env_ids_without_torch_or_pymunk():
    code = ("import sys, gymnasium, crop_verify\n"
            "assert 'crop_verify/FixedObstacles-v0' in gymnasium.registry\n"
            "assert gymnasium.spec('crop_verify/Evaluation-v0').max_episode_steps == 400\n"
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    run = _fresh(code)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"


@pytest.mark.slow
@pytest.mark.parametrize("args, status", [
    (["--help"], "0"), (["properties", "path", "hardcoded"], "0"), (["properties", "show", "contact"], "0"),
    (["train", "--help"], "0"), (["verify", "--help"], "0"), (["nonexistent.onnx", "hardcoded"], "2"),
    (["train", "--env", "crop_verify/Nope-v0", "--out", "never-written"], "2"),
    (["experiment", "missing.toml"], "2")])
def test_help_errors_and_properties_commands_import_no_torch(args, status):
    code = ("import sys\nfrom crop_verify.cli import main\n"
            f"try:\n    main({args!r})\nexcept SystemExit as exc:\n    code = exc.code\n"
            f"print(code, sorted(m for m in {HEAVY!r} if m in sys.modules), file=sys.stderr)")
    run = _fresh(code)
    code, heavy = run.stderr.strip().splitlines()[-1].split(" ", 1)
    assert heavy == "[]", run.stderr
    assert code == status, run.stderr


def _setuptools_major() -> int:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return int(version("setuptools").split(".")[0])
    except (PackageNotFoundError, ValueError):
        return 0


@pytest.mark.slow
def test_wheel_carries_the_data_and_works_outside_the_checkout(tmp_path):
    wheels, target, elsewhere = tmp_path / "whl", tmp_path / "site", tmp_path / "cwd"
    elsewhere.mkdir()
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    # the venv's setuptools builds it when it is new enough for pyproject's license fields (77); else pip fetches one
    isolation = ["--no-build-isolation"] if _setuptools_major() >= 77 else []
    subprocess.run([*pip, "wheel", "--no-deps", *isolation, "-w", str(wheels), str(REPO)], check=True,
                   cwd=tmp_path, timeout=300)
    (wheel,) = wheels.glob("crop_verify-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {f"crop_verify/data/properties/{n}.json" for n in property_sets()} <= set(names)
    assert {f"crop_verify/data/examples/{n}" for n in examples()} <= set(names)
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    subprocess.run([*pip, "install", "--no-deps", "--target", str(target), str(wheel)], check=True, timeout=300)
    env = {**os.environ, "PYTHONPATH": str(target)}
    code = ("import crop_verify, gymnasium\n"
            "from crop_verify.properties import load_properties\n"
            "from crop_verify.rl.ppo import Trainer\nfrom crop_verify.rl.config import TrainConfig\n"
            "assert 'crop_verify/DynamicObstacles-v0' in gymnasium.registry\n"
            "print(crop_verify.__file__, len(load_properties('hardcoded')), len(load_properties('crop_fixed')))\n"
            "Trainer(TrainConfig(env='crop_verify/FixedObstacles-v0', method='ppo_violation', num_envs=1)).close()")
    run = _fresh(code, cwd=elsewhere, env=env)
    assert run.returncode == 0, run.stderr
    location, hard, crop = run.stdout.split()
    assert Path(location).is_relative_to(target) and int(hard) == 8 and int(crop) > 0
    path = subprocess.run([sys.executable, "-m", "crop_verify", "properties", "path", "hardcoded"], cwd=elsewhere,
                          env=env, capture_output=True, text=True, timeout=60)
    assert path.returncode == 0, path.stderr
    assert Path(path.stdout.strip()) == target / "crop_verify/data/properties/hardcoded.json"
