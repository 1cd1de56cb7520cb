"""Progress: a bar on a terminal, timed plain lines in a pipe or a log."""

import io

import pytest
from click.testing import CliRunner

from crop_verify.cli import cli
from crop_verify.progress import Progress


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_plain_lines_every_interval_and_a_last_one():
    out, clock = io.StringIO(), Clock()
    with Progress(300_000, "demo", "step", file=out, tty=False, interval=10.0, unit_scale=True, clock=clock) as bar:
        for _ in range(30):
            clock.now += 1.0
            bar.update(10_000)
            bar.set_postfix({"failed": 0, "cost": 1.23456})
    lines = out.getvalue().splitlines()
    assert lines == ["demo: 100k/300k step (33 %), 00:10, failed=0, cost=1.235",
                     "demo: 200k/300k step (67 %), 00:20, failed=0, cost=1.235",
                     "demo: 300k/300k step (100 %), 00:30, failed=0, cost=1.235"]
    assert "\r" not in out.getvalue()


def test_nothing_when_disabled_and_no_line_when_nothing_moved():
    out = io.StringIO()
    with Progress(10, "x", file=out, tty=False, enabled=False) as bar:
        bar.update(5)
    with Progress(10, "y", file=out, tty=False):
        pass
    assert out.getvalue() == ""


def test_a_terminal_gets_the_tqdm_bar():
    out = io.StringIO()
    with Progress(4, "bar", "update", file=out, tty=True) as bar:
        bar.update(4)
    assert "\r" in out.getvalue() and "4/4" in out.getvalue()


@pytest.mark.slow
def test_train_in_a_pipe_prints_plain_progress_lines(tmp_path):
    result = CliRunner().invoke(cli, ["train", "--env", "crop_verify/FixedObstacles-v0", "--steps", "64", "--out",
                                      str(tmp_path / "run"), "--num-envs", "2", "--num-steps", "32",
                                      "--num-minibatches", "2", "--update-epochs", "1", "--hidden", "8"])
    assert result.exit_code == 0, result.output
    lines = result.stderr.splitlines()
    assert lines and lines[-1].startswith("ppo FixedObstacles-v0: 1/1 update (100 %), ") and "success=" in lines[-1]
    assert "\r" not in result.stderr


def test_verify_in_a_pipe_prints_a_plain_line_per_finished_property(capsys):
    from crop_verify import cli as cli_module
    from crop_verify.properties import load_properties
    from crop_verify.verify import VerificationResult

    props = load_properties("contact")
    shown = cli_module._SetProgress(props)
    for k, prop in enumerate(props):
        shown.interval(0.0, 50.0)
        shown.finished(k, VerificationResult(prop.name, 0.0, 50.0, "bounded", "time", 10, 1.0, "crown"))
    shown.finished(0, VerificationResult(props.properties[0].name, 1.0, 2.0, "bounded", "time", 10, 1.0, "crown"))
    shown.bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert "\r" not in "".join(lines) and shown.bar.n == len(props)  # a refined property is not counted twice
    names = [line.split(":")[0] for line in lines if "% bounded" in line]
    assert names == [p.name for p in props] + [props.properties[0].name]
    assert lines[0] == f"{props.properties[0].name}: [0.0000, 50.0000] % bounded (time, 1.0 s)"


def test_verify_progress_counts_properties_done_and_names_the_current_one(capsys):
    from crop_verify import cli as cli_module
    from crop_verify.properties import load_properties
    from crop_verify.verify import VerificationResult

    props = load_properties("contact")
    names = [p.name for p in props]
    shown = cli_module._SetProgress(props)
    shown.interval(0.02249, 100.0)
    assert shown.bar.format_line(0.0) == f"verify: 0/{len(props)} properties done (0 %), 00:00, " \
                                         f"current={names[0]} [0.0224, 100.0000] %"
    shown.finished(0, VerificationResult(names[0], 0.02249, 100.0, "bounded", "time", 10, 1.0, "crown"))
    shown.interval(0.0, 50.0)
    assert shown.bar.format_line(0.0).endswith(f"1/{len(props)} properties done (12 %), 00:00, "
                                               f"current={names[1]} [0.0000, 50.0000] %")
    for k in range(1, len(props)):
        shown.finished(k, VerificationResult(names[k], 0.00001, 0.00002, "exact", "decided", 1, 0.5, "crown"))
    # the last line is a count, not the last property's interval read as a total
    assert shown.bar.format_line(0.0) == f"verify: {len(props)}/{len(props)} properties done (100 %), 00:00"
    shown.bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == f"{names[0]}: [0.0224, 100.0000] % bounded (time, 1.0 s)"  # as the table rounds it
    assert lines[1] == f"{names[1]}: 0.000015 % exact (decided, 0.5 s)"
