"""The ``crop-verify`` command: a thin click group; every command calls library functions the tests call too.

``crop-verify MODEL PROPS`` is shorthand for ``crop-verify verify MODEL PROPS``. Bad input of any command
(missing file, malformed JSON, model/properties mismatch, unsupported ONNX op, bad option value) is reported as
one line on stderr with exit status 2, never a traceback: those errors are ``crop_verify.errors.InputError``s.
Any other exception is a bug and shows its traceback.
"""

from __future__ import annotations

import codecs
import difflib
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from crop_verify import __version__
from crop_verify.errors import InputError
from crop_verify.export import FORMATS as EXPORT_FORMATS
from crop_verify.export import describe, export_properties, find_property, load_source, summarise
from crop_verify.io import atomic_write_json, atomic_write_text, check_file, check_output, single_line
from crop_verify.limits import MAX_CHECK_POINTS, MAX_DATA_BYTES, MAX_EPISODES, MAX_SAMPLES, MAX_SECONDS, MAX_SEED
from crop_verify.properties import PropertySet, load_property_file
from crop_verify.registry import DEFAULT_SEMANTICS, METHODS, POLICY_FILE, SEMANTICS, Status, Stop
from crop_verify.rl.config import TrainConfig, config_from_options, option_kinds
from crop_verify.shipped import example_path, examples, is_bare_name, property_set_path, property_sets
from crop_verify.verify_options import CHECK_POINTS, SAMPLES, VerifyOptions

if TYPE_CHECKING:
    import numpy as np

    from crop_verify.verify import VerificationResult

# torch, onnx and the verifier are imported by the commands that use them, so that --help, bad-input errors and
# the properties commands start at once; the choices below restate the verifier's (tests check that they agree).
FORMATS = ("table", "markdown", "latex", "csv")
BAD_INPUT = (InputError, OSError)  # every bad-input error of the package (PropertyError, OnnxError, ...) is an
# InputError; any other exception (a plain ValueError included) is a bug and shows its traceback
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


MAX_MESSAGE = 2000  # characters of an error line (a hostile file can make a message as long as itself)


def _one_line(message: str) -> str:
    text = single_line(message) or "error"
    return text if len(text) <= MAX_MESSAGE else text[:MAX_MESSAGE - 3] + "..."


class _Finite(click.FloatRange):
    """A ``FloatRange`` that refuses ``inf`` and ``nan`` too (click's lets ``nan`` through every bound)."""

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        number = click.FLOAT.convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return super().convert(number, param, ctx)


_SECONDS = _Finite(min=0, max=MAX_SECONDS, min_open=True)
_SEED = click.IntRange(0, MAX_SEED)


def _outputs(*paths: str | Path | None) -> None:
    """Refuse, before any work, an output file that cannot be written (``io.check_output``); ``-`` is stdout."""
    for path in paths:
        if path is not None and str(path) != "-":
            check_output(path, InputError)


class DefaultGroup(click.Group):
    """A group that runs ``default_command`` when the first argument is not a subcommand or a group option,
    and turns every bad-input error into one line on stderr with exit status 2."""

    default_command = "verify"

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and args[0] not in ("-h", "--help", "--version") \
                and not _misspelt_command(args[0], self.commands):
            args = [self.default_command, *args]
        return super().parse_args(ctx, args)

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None, **extra: Any) -> None:
        extra.pop("standalone_mode", None)
        try:
            code = super().main(args, prog_name or "crop-verify", standalone_mode=False, **extra)
        except click.exceptions.NoArgsIsHelpError:
            click.echo("crop-verify: error: missing MODEL and PROPS (see crop-verify --help)", err=True)
            sys.exit(EXIT_BAD_INPUT)
        except click.ClickException as exc:
            click.echo(f"crop-verify: error: {_one_line(exc.format_message())}", err=True)
            sys.exit(exc.exit_code)
        except click.Abort:
            click.echo("crop-verify: interrupted", err=True)
            sys.exit(EXIT_INTERRUPTED)
        except BAD_INPUT as exc:
            click.echo(f"crop-verify: error: {_one_line(str(exc))}", err=True)
            sys.exit(EXIT_BAD_INPUT)
        sys.exit(code if isinstance(code, int) else 0)


def _misspelt_command(word: str, commands: Sequence[str]) -> bool:
    """True for a first argument that is no file but close to a command's name (``verfy``): click then says "No
    such command 'verfy'. Did you mean 'verify'?" instead of reading it as a MODEL."""
    return is_bare_name(word) and not Path(word).exists() and bool(difflib.get_close_matches(word, commands, n=1))


def _sniff(path: Path) -> str | None:
    """What the first bytes of ``path`` are: ``"text"`` (JSON, VNN-LIB: UTF-8 without control characters),
    ``"onnx"`` (binary, starting as an ONNX ModelProto does: its ir_version field), ``"binary"``; None when it is
    not a readable regular file or empty (the reader reports that; a named pipe is never opened here)."""
    if not path.is_file():
        return None
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return None
    if not head:
        return None
    try:
        text = codecs.getincrementaldecoder("utf-8-sig")().decode(head)  # a character cut at 4096 bytes is fine
    except UnicodeDecodeError:
        text = None
    if text is not None and not any(ord(c) < 32 and c not in "\t\n\r\f\v" for c in text):
        return "text"
    return "onnx" if head[:1] == b"\x08" else "binary"


def _check_kinds(model: Path | None, props: Path | None, command: str = "crop-verify") -> None:
    """Refuse, in one line and before anything is loaded, an ONNX model given as the property file (saying so when
    the two arguments are swapped), any other binary property file, and a text file given as the model."""
    model_kind = None if model is None else _sniff(model)
    props_kind = None if props is None else _sniff(props)
    model_is_props = model is not None and (model_kind == "text" or (model_kind is None and is_bare_name(model)))
    if props_kind == "onnx" and model_is_props:
        raise InputError(f"the arguments are swapped: {props} is the ONNX model and {model} the properties; the "
                         f"model comes first: {command} {props} {model}")
    if props_kind == "onnx":
        raise InputError(f"{props}: an ONNX model, not a property file (JSON or VNN-LIB)")
    if props_kind == "binary":
        raise InputError(f"{props}: a binary file, not a property file (JSON or VNN-LIB text)")
    if model_kind == "text":
        raise InputError(f"{model}: a text file, not an ONNX model (the model comes first, then the properties)")


@click.group(cls=DefaultGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="crop-verify")
def cli() -> None:
    """Safe deep RL with formal verification: certified and sampled violation of safety properties."""


class _SetProgress:
    """Progress of a property set on stderr: a bar (terminal) or timed lines (pipe, log) counting the properties
    done, with the current property's name and live certified interval beside it, and one line per finished
    property, rounded as the table rounds it."""

    def __init__(self, props: PropertySet) -> None:
        from crop_verify.progress import Progress

        self.bar = Progress(len(props), "verify", "properties done")
        self.names = [p.name for p in props]
        self.done: set[int] = set()

    def interval(self, lower: float, upper: float) -> None:
        from crop_verify.results import certified_cells

        # verify_properties runs the open properties in order, then (--total-time) refines the widest again
        left = [name for i, name in enumerate(self.names) if i not in self.done]
        low, high = certified_cells(lower, upper, Status.BOUNDED)
        self.bar.set_postfix({"current": f"{left[0] if left else 'refining the widest'} [{low}, {high}] %"})

    def finished(self, index: int, result: VerificationResult) -> None:
        from crop_verify.results import certified_cells

        low, high = certified_cells(result.lower_pct, result.upper_pct, result.status)
        value = low if result.status == Status.EXACT else f"[{low}, {high}]"
        self.bar.write(f"{result.name}: {value} % {result.status} ({result.stop}, {result.seconds:.1f} s)")
        if index not in self.done:
            self.done.add(index)
            self.bar.update(1)
        if len(self.done) == len(self.names):
            self.bar.set_postfix({})


def _verify_options(command: Any) -> Any:
    """One ``--name`` option per user field of ``VerifyOptions``, with its default, choices and help."""
    for f in reversed(VerifyOptions.user_fields()):
        key = VerifyOptions.key(f)
        kind = click.Choice(f.metadata["choices"]) if f.metadata["choices"] else f.type
        kind = {"float": float, "int": int, "str": str}.get(kind, kind) if isinstance(kind, str) else kind
        command = click.option("--" + key.replace("_", "-"), key, type=kind, default=f.default, show_default=True,
                               help=f.metadata["help"])(command)
    return command


@cli.command()
@click.argument("model", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("props_path", metavar="PROPS", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--total-time", type=_SECONDS,
              help="Seconds for the whole set: shared by the open properties, the widest intervals refined first.")
@_verify_options
@click.option("--samples", type=click.IntRange(1, MAX_SAMPLES), default=SAMPLES, show_default=True,
              help="Uniform points per property for the sampled estimate.")
@click.option("--seed", type=_SEED, default=0, show_default=True, help="Seed of the sampled estimate and the check.")
@click.option("--check-points", type=click.IntRange(1, MAX_CHECK_POINTS), default=CHECK_POINTS, show_default=True,
              help="Random points per box for the onnxruntime cross-check.")
@click.option("--format", "fmt", type=click.Choice(FORMATS), default="table", show_default=True,
              help="Rendering printed on stdout.")
@click.option("--json", "json_path", metavar="PATH", help="Write the results document here ('-': stdout only).")
@click.option("--witnesses", "witness_path", type=click.Path(dir_okay=False, path_type=Path), metavar="PATH",
              help="Write certified violating boxes and sampled counterexample states here (JSON).")
def verify(model: Path, props_path: Path, total_time: float | None, samples: int, seed: int, check_points: int,
           fmt: str, json_path: str | None, witness_path: Path | None, **choices: Any) -> None:
    """Certified and sampled violation of every property of PROPS (a file, or a shipped set's name such as
    'hardcoded') for the ONNX policy MODEL."""
    _check_kinds(model, props_path)
    props = load_property_file(props_path)
    check_file(model, InputError, MAX_DATA_BYTES)  # before torch and onnx are imported: a typo is reported at once
    _outputs(json_path, witness_path)
    import torch

    from crop_verify.estimate import counterexamples, property_tensors
    from crop_verify.pipeline import verify_model
    from crop_verify.results import render, wide_notes, witnesses_document
    options = VerifyOptions.from_user(choices, witnesses=witness_path is not None)
    shown = _SetProgress(props)

    def partial(document: dict[str, Any]) -> None:
        if json_path not in (None, "-"):
            atomic_write_json(json_path, document)  # a killed run keeps what finished

    try:
        run = verify_model(model, props, props_path, options, samples, seed, check_points, total_time,
                           shown.interval, partial, shown.finished)
    finally:
        shown.bar.close()
    net, doc, verified = run.net, run.document, run.results
    if witness_path is not None:
        lower, upper, forbidden, argmin = property_tensors(props, torch.float64)
        points = counterexamples(net.to_torch(), lower, upper, forbidden, samples,
                                 torch.Generator().manual_seed(seed), argmin, limit=100) if len(props) else []
        atomic_write_json(witness_path, witnesses_document(
            model, props_path, props, [_boxes(v) for v in verified], points))
    if json_path == "-":
        click.echo(json.dumps(doc, indent=1))
    else:
        if json_path is not None:
            atomic_write_json(json_path, doc)
        click.echo(render(doc, fmt), nl=False)
        if fmt == "table":
            click.echo(wide_notes(doc, props), nl=False)
    if any(v.stop == Stop.INTERRUPT for v in verified):
        sys.exit(EXIT_INTERRUPTED)


def _boxes(result: VerificationResult) -> np.ndarray | None:
    import numpy as np

    return None if result.violating_boxes is None else np.asarray(result.violating_boxes)


def _train_options(command: Any) -> Any:
    """One ``--name`` option per hyper-parameter of ``TrainConfig``; unset options keep the dataclass default."""
    for name, (kind, default) in reversed(option_kinds().items()):
        flag = "--" + name.replace("_", "-")
        shown = ",".join(map(str, default)) if kind is tuple else ("per env" if default is None else default)
        if kind is bool:
            command = click.option(f"{flag}/--no-{flag[2:]}", name, default=None, help=f"[default: {shown}]")(command)
        else:
            command = click.option(flag, name, type=str if kind is tuple else kind, default=None,
                                   metavar="LIST" if kind is tuple else None, help=f"[default: {shown}]")(command)
    return command


@cli.command()
@click.option("--env", required=True, help="Environment id, e.g. crop_verify/FixedObstacles-v0.")
@click.option("--method", type=click.Choice(METHODS), default="ppo", show_default=True)
@click.option("--steps", type=click.IntRange(min=1), default=TrainConfig.steps, show_default=True,
              help="Env steps (rounded up to whole rollouts).")
@click.option("--seed", type=_SEED, default=0, show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Run directory.")
@click.option("--resume", is_flag=True, help="Continue the unfinished run in --out from its last checkpoint.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_train_options
def train(env: str, method: str, steps: int, seed: int, out: Path, resume: bool, quiet: bool, **options: Any) -> None:
    """Train a policy with one of the safe PPO methods (docs/training.md); hyper-parameters as options."""
    from crop_verify.rl import train as run_training

    config = config_from_options(env, method, steps, seed, options)
    if run_training(config, out, resume=resume, progress=not quiet):
        click.echo(f"{out}: trained {method} on {env} ({config.num_updates} updates); wrote {POLICY_FILE}")
    else:
        click.echo(f"{out}: this run is already finished; not retrained")


@cli.command()
@click.argument("policy", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--env", required=True, help="Environment id, e.g. crop_verify/Evaluation-v0.")
@click.option("--episodes", type=click.IntRange(1, MAX_EPISODES), default=10, show_default=True)
@click.option("--seed", type=click.IntRange(0, MAX_SEED - MAX_EPISODES), default=0, show_default=True,
              help="Reset seed of the first episode.")
@click.option("--properties", "props_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Also report the sampled violation of these properties (a file, or a shipped set: hardcoded).")
@click.option("--samples", type=click.IntRange(1, MAX_SAMPLES), default=10_000, show_default=True,
              help="Uniform points per property box.")
@click.option("--json", "json_path", metavar="PATH", help="Write the evaluation here ('-': stdout only).")
@click.option("--gif", "gif_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Record the first episode (seed --seed) as a GIF.")
@click.option("--gif-failed", "failed_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Record the first argmax episode the policy fails or is pinned in as a GIF (none: not written).")
def evaluate(policy: Path, env: str, episodes: int, seed: int, props_path: Path | None, samples: int,
             json_path: str | None, gif_path: Path | None, failed_path: Path | None) -> None:
    """Episodes of the ONNX POLICY (argmax action): successes, mean cost, mean violation (docs/training.md)."""
    _check_kinds(policy, props_path)
    check_file(policy, InputError, MAX_DATA_BYTES)
    props = load_property_file(props_path) if props_path is not None else None  # before the episodes, not after
    _outputs(json_path, gif_path, failed_path)
    from crop_verify.evaluate import evaluate_policy, failed_seed, format_evaluation, record_policy_gif

    result = evaluate_policy(policy, env, episodes, seed, props, samples, progress=True)
    if json_path == "-":
        click.echo(json.dumps(result, indent=1))
    else:
        if json_path is not None:
            atomic_write_json(json_path, result)
        click.echo(format_evaluation(result), nl=False)
    if gif_path is not None:
        record_policy_gif(policy, env, gif_path, seed, progress=True)
    if failed_path is not None:
        failed = failed_seed(result)
        if failed is None:
            click.echo(f"{failed_path}: not written: every episode succeeded unpinned", err=True)
        else:
            record_policy_gif(policy, env, failed_path, failed, progress=True)


@cli.command()
@click.argument("config_path", metavar="CONFIG", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--jobs", type=click.IntRange(min=1), default=None, help="Runs at once  [default: the CPU count]")
@click.option("--out", "runs_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Runs directory  [default: runs/<name>]")
@click.option("--backend", type=click.Choice(("local", "ray")), default="local", show_default=True,
              help="Where the runs execute: processes on this machine, or Ray tasks (pip install 'crop-verify[ray]').")
@click.option("--address", default=None, help="The Ray cluster to join (e.g. auto, ray://head:10001)  "
              "[default: a local Ray instance]")
def experiment(config_path: Path, jobs: int | None, runs_dir: Path | None, backend: str, address: str | None) -> None:
    """Train, verify and evaluate every (method, env, seed) of CONFIG (docs/experiments.md); reruns resume."""
    from crop_verify.experiment import format_summary, load_config, run_experiment

    config = load_config(config_path)
    runs_dir = runs_dir or Path("runs") / config.name
    command = (f"crop-verify experiment {config_path} --out {runs_dir}" + (f" --jobs {jobs}" if jobs else "")
               + (f" --backend {backend}" if backend != "local" else "") + (f" --address {address}" if address else ""))
    outcomes = run_experiment(config, runs_dir, jobs, command, backend=backend, address=address)
    click.echo(format_summary(outcomes))
    if any(o.status == "failed" for o in outcomes):
        sys.exit(1)


@cli.command()
@click.argument("runs_dir", metavar="RUNS_DIR", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Report directory, e.g. reports/paper.")
@click.option("--window", type=click.IntRange(min=1), default=5, show_default=True,
              help="Updates in the trailing mean of the training curves.")
@click.option("--fraction", type=click.FloatRange(0, 1, min_open=True), default=0.1, show_default=True,
              help="Share of the last updates averaged for 'at convergence'.")
@click.option("--sweep", "sweep_dir", type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Pilot training runs of the penalty coefficients, reported with the rule's picks.")
def report(runs_dir: Path, out_dir: Path, window: int, fraction: float, sweep_dir: Path | None) -> None:
    """The paper's tables and figures, checks and claims, from the runs in RUNS_DIR (docs/experiments.md)."""
    from crop_verify.report import build_report

    command = (f"crop-verify report {runs_dir} --out {out_dir} --window {window} --fraction {fraction}"
               + (f" --sweep {sweep_dir}" if sweep_dir else ""))
    click.echo(build_report(runs_dir, out_dir, command, window, fraction, sweep_dir=sweep_dir))


@cli.group()
def properties() -> None:
    """Audit property sets: export them for other verifiers, summarise and draw them."""


@properties.command("path")
@click.argument("name", required=False)
def properties_path(name: str | None) -> None:
    """Print the file of the shipped property set NAME (e.g. hardcoded); without NAME, list the shipped sets."""
    if name is None:
        for shipped in property_sets():
            click.echo(f"{shipped}\t{property_set_path(shipped)}")
    else:
        click.echo(str(property_set_path(name, click.BadParameter)))


@cli.group("examples")
def examples_group() -> None:
    """Small example files shipped in the package (VNN-LIB), for first tries without other files."""


@examples_group.command("path")
@click.argument("name", required=False)
def examples_path(name: str | None) -> None:
    """Print the file of the shipped example NAME (e.g. P_back.vnnlib); without NAME, list them with their files."""
    if name is None:
        for shipped in examples():
            click.echo(f"{shipped}\t{example_path(shipped)}")
    else:
        click.echo(str(example_path(name, click.BadParameter)))


@properties.command("export")
@click.argument("source", metavar="RUN_OR_FILE", type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=click.Choice(EXPORT_FORMATS), required=True)
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path))
@click.option("--last-episodes", "episodes", type=click.IntRange(min=1),
              help="Only the properties CROP collected in the last N episodes of the run.")
def properties_export(source: Path, fmt: str, out_dir: Path, episodes: int | None) -> None:
    """Write the set of RUN_OR_FILE (a property file, or a run dir's properties.json) as JSON, VNN-LIB or CSV."""
    _check_kinds(None, source)
    paths = export_properties(source, fmt, out_dir, episodes)
    click.echo(f"{len(paths)} {fmt} file{'s' if len(paths) != 1 else ''} in {out_dir}")


@properties.command("show")
@click.argument("source", metavar="FILE", type=click.Path(path_type=Path))
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Draw one property's lidar intervals around the robot (PNG, PDF or SVG by the suffix).")
@click.option("--property", "name", help="The property to describe and draw  [default: the first]")
def properties_show(source: Path, plot_path: Path | None, name: str | None) -> None:
    """Summarise the set in FILE (or a run dir): counts, forbidden actions, interval widths."""
    _check_kinds(None, source)
    props = load_source(source)
    prop = find_property(props, name) if name is not None or plot_path is not None else None
    click.echo(summarise(props, str(source)))
    if prop is not None:
        click.echo(describe(prop, props))
        if plot_path is not None:
            from crop_verify.plots import polar_property, save_figure

            save_figure(polar_property(prop, props), plot_path)
            click.echo(f"{plot_path}: {prop.name}")

@cli.group()
def vnncomp() -> None:
    """Answer VNN-COMP instances (onnx, vnnlib, timeout) as sat, unsat or timeout, one or a whole list."""


@vnncomp.command("run")
@click.argument("model", type=click.Path(dir_okay=False, path_type=Path))
@click.argument("spec", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--timeout", type=_SECONDS, required=True, help="Seconds in all.")
@click.option("--result", "result_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the competition's result file here.")
@click.option("--semantics", type=click.Choice(SEMANTICS), default=DEFAULT_SEMANTICS, show_default=True,
              help="float32: about the model as onnxruntime runs it; float64: about the extracted network in exact "
                   "arithmetic.")
def vnncomp_run(model: Path, spec: Path, timeout: float, result_path: Path | None, semantics: str) -> None:
    """Answer one instance: the answer word on the first line of stdout, then a confirmed counterexample."""
    for path in (model, spec):
        check_file(path, InputError, MAX_DATA_BYTES)
    _check_kinds(model, spec, "crop-verify vnncomp run")
    _outputs(result_path)
    from crop_verify.vnncomp import solve

    answer = solve(model, spec, timeout, semantics=semantics)
    click.echo(answer.text(), nl=False)
    click.echo(f"{answer.result} in {answer.seconds:.2f} s ({answer.how})", err=True)
    if result_path is not None:
        atomic_write_text(result_path, answer.text())


@vnncomp.command("batch")
@click.argument("instances", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--reference", type=click.Path(dir_okay=False, path_type=Path),
              help="Published answers (onnx, vnnlib, answer columns) to count wrong answers against.")
@click.option("--out", "out_path", type=click.Path(dir_okay=False, path_type=Path), default=Path("vnncomp.csv"),
              show_default=True, help="Results CSV, written after every instance; a rerun resumes from it.")
@click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Instances at once (each its own timeout: on a busy machine they slow each other).")
@click.option("--backend", type=click.Choice(("local", "ray")), default="local", show_default=True,
              help="Run the instances in this process, or as Ray tasks (pip install 'crop-verify[ray]').")
@click.option("--address", default=None, help="The Ray cluster to join (e.g. auto, ray://head:10001).")
@click.option("--semantics", type=click.Choice(SEMANTICS), default=DEFAULT_SEMANTICS, show_default=True,
              help="float32: about the model as onnxruntime runs it; float64: about the extracted network in exact "
                   "arithmetic.")
def vnncomp_batch(instances: Path, reference: Path | None, out_path: Path, jobs: int, backend: str,
                  address: str | None, semantics: str) -> None:
    """Answer every instance of the list INSTANCES (onnx,vnnlib,timeout; paths relative to its folder)."""
    from crop_verify.backend import check_backend
    from crop_verify.progress import Progress
    from crop_verify.vnncomp import read_instances, read_reference, run_batch, summary

    for path in (instances, reference, out_path if out_path.exists() else None):  # read whole: regular files only
        if path is not None:
            check_file(path, InputError)
    _outputs(out_path)
    check_backend(backend, address)
    todo = read_instances(instances)
    known = read_reference(reference) if reference is not None else {}
    bar = Progress(len(todo), "vnncomp", "instances")

    def on_result(row: dict[str, str]) -> None:
        mark = " WRONG" if row["wrong"] else ""
        bar.write(f"{row['onnx']} {row['vnnlib']}: {row['result']} {float(row['seconds']):.2f} s{mark}")
        bar.update(1)

    try:
        rows = run_batch(todo, out_path, known, on_result, backend, address, jobs, semantics)
    finally:
        bar.close()
    click.echo(summary(rows, known))


def main(argv: Sequence[str] | None = None) -> None:
    """Entry point of the ``crop-verify`` console script and of ``python -m crop_verify``."""
    from crop_verify.runtime import configure_process

    configure_process()
    for stream in (sys.stdout, sys.stderr):  # a file name of undecodable bytes prints escaped, never fails
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    cli.main(argv, prog_name="crop-verify")
