"""Hostile inputs through the real ``crop-verify`` command (issue 21): a probe, and the cases the tests run.

Every case writes its files into a fresh folder and runs one ``crop-verify`` command there in a subprocess under a
time cap and an address-space cap (``resource.setrlimit`` in the child). A case expecting a refusal passes when the
command exits with status 2 and prints exactly one line on stderr (``crop-verify: error: ...``), no traceback, and
every file that was there before is byte-identical afterwards; a case expecting success (exit 0, e.g. an export of
hostile text, or a batch that goes on past a bad instance) has its own check. The tally counts tracebacks, hangs,
memory errors and rows lost (fewer rows in a pre-existing CSV file afterwards).

    python tests/hostile_probe.py                 # every case, 2 at a time
    python tests/hostile_probe.py --group onnx    # one class; --list names them; --jobs N; --keep DIR; --verbose
    python tests/hostile_probe.py --source ../old --time-cap 15   # the same cases against another checkout

``CASES`` carries the issue's classes as data (``group``): injection, utf8, bounded, quadratic, small, onnx,
vnnlib, options, resume, report, minor, vnncomp, new. tests/test_hostile_inputs.py runs them.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from collections import Counter
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SOURCE = REPO  # the checkout whose package the commands run (--source: another one, e.g. before a fix)
TIME_CAP = 60.0  # seconds per command
MEMORY_CAP = 6 * 2**30  # bytes of address space per command
ENV_V1 = "crop_verify/FixedObstacles-v1"
TRAIN = ["train", "--env", ENV_V1, "--method", "ppo_crop", "--steps", "384", "--num-envs", "2", "--num-steps", "32",
         "--num-minibatches", "2", "--update-epochs", "1", "--samples", "100", "--hidden", "16,16",
         "--checkpoint-every", "2", "--quiet"]
"""A 6-update run (checkpoints at updates 2, 4 and 6); the fixture's killed copy stopped after update 3."""


# --- fixtures -------------------------------------------------------------------------------------------------


def onnx_bytes(nodes: list, inits: list = (), dims: list | None = None, opset: int = 13) -> bytes:
    """A graph ``x`` (float, ``dims``, default ``[None, 2]``) -> ``y`` of ``nodes`` and initializers ``inits``."""
    from onnx import TensorProto, helper

    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, dims or [None, 2])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], list(inits))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = 8
    return model.SerializeToString()


def tensor(name: str, values, dtype=None):
    import numpy as np
    from onnx import numpy_helper

    return numpy_helper.from_array(np.asarray(values, dtype=dtype or np.float32), name)


def gemm(source: str = "x", out: str = "y") -> tuple[list, list]:
    """The 2 -> 3 network of the fixtures: ``y = W x + b`` (y0 = x0, y1 = 0.5, y2 = -1)."""
    from onnx import helper

    return ([helper.make_node("Gemm", [source, "W", "b"], [out], transB=1)],
            [tensor("W", [[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]), tensor("b", [0.0, 0.5, -1.0])])


PROPS = {"format": "crop-verify/properties", "version": 1, "input_size": 2, "num_actions": 3, "properties": [
    {"name": "P_half", "lower": [0.0, 0.0], "upper": [1.0, 1.0], "forbidden_actions": [0]},
    {"name": "P_never", "lower": [0.0, 0.0], "upper": [1.0, 1.0], "forbidden_actions": [2]}]}
SPEC = ("(declare-const X_0 Real)\n(declare-const X_1 Real)\n(declare-const Y_0 Real)\n(declare-const Y_1 Real)\n"
        "(declare-const Y_2 Real)\n(assert (>= X_0 0.0))\n(assert (<= X_0 1.0))\n(assert (>= X_1 0.0))\n"
        "(assert (<= X_1 0.1))\n(assert (>= Y_0 0.75))\n")
TOML = ('name = "probe"\nmethods = ["ppo"]\nenvs = ["crop_verify/FixedObstacles-v1"]\nseeds = 1\nsteps = 64\n')

BUILD_RUNS = textwrap.dedent('''
    import json, shutil, sys
    from pathlib import Path
    import torch
    from crop_verify.cli import cli
    from crop_verify.rl import TrainConfig, train
    from crop_verify.rl.checkpoint import encode_state, read_checkpoint
    root, args = Path(sys.argv[1]), json.loads(sys.argv[2])
    killed = root / "killed"
    def stop(row):
        if row["update"] == 3:
            raise KeyboardInterrupt
    config = TrainConfig(env=args[args.index("--env") + 1], method="ppo_crop", steps=384, num_envs=2, num_steps=32,
                         num_minibatches=2, update_epochs=1, samples=100, hidden=(16, 16), checkpoint_every=2)
    try:
        train(config, killed, progress=False, on_update=stop)
    except KeyboardInterrupt:
        pass
    state = read_checkpoint(killed / "checkpoint.pt")
    torch.save({"update": state["update"]}, root / "missing_keys.pt")
    state["agent"] = {k: torch.zeros(3) for k in state["agent"]}
    torch.save(encode_state(state), root / "wrong_shapes.pt")
    shutil.copytree(killed, root / "finished")
    train(config, root / "finished", resume=True, progress=False)
''')


class Fixtures:
    """Files the cases copy, made once per probe (``root``): a tiny model and its properties, a VNN-LIB spec, a
    killed and a finished training run, and a runs dir the report reads."""

    def __init__(self, root: Path) -> None:
        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        self.model = root / "model.onnx"
        if not self.model.exists():
            nodes, inits = gemm()
            self.model.write_bytes(onnx_bytes(nodes, inits))
            (root / "props.json").write_text(json.dumps(PROPS))
            (root / "spec.vnnlib").write_text(SPEC)
        self.props, self.spec = root / "props.json", root / "spec.vnnlib"

    def runs(self) -> Path:
        """The training runs (built on first use, about a minute): ``killed``, ``finished``, and the runs dir."""
        if not (self.root / "runs" / "done.txt").exists():
            for name in ("killed", "finished", "runs"):
                shutil.rmtree(self.root / name, ignore_errors=True)
            subprocess.run([sys.executable, "-c", BUILD_RUNS, str(self.root), json.dumps(TRAIN)], check=True,
                           cwd=REPO, env=_env())
            run = self.root / "runs" / "FixedObstacles-v1" / "ppo_crop" / "seed0"
            shutil.copytree(self.root / "finished", run)
            subprocess.run([sys.executable, "-m", "crop_verify", str(run / "policy.onnx"), "hardcoded", "--time-limit",
                            "0.2", "--samples", "100", "--json", str(run / "verification.json")], check=True,
                           cwd=REPO, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            (run / "evaluation.json").write_text(json.dumps({"format": "crop-verify/evaluation", "version": 1,
                                                             "env": "crop_verify/Evaluation-v1", "episodes": 2,
                                                             "success_rate": 0.5, "mean_cost": 1.0}))
            (run / "timing.json").write_text(json.dumps({"format": "crop-verify/timing", "version": 1,
                                                         "seconds": {"train": 10.0, "verify": 2.0}}))
            runs = self.root / "runs"
            (runs / "summary.json").write_text(json.dumps({"format": "crop-verify/summary", "version": 1, "jobs": 1,
                                                           "wall_seconds": 12.0, "outcomes": [{"status": "complete"}]}))
            config = {"name": "probe", "methods": ["ppo_crop"], "envs": [ENV_V1], "seeds": [0], "steps": 384}
            (runs / "experiment.json").write_text(json.dumps({"format": "crop-verify/experiment", "version": 1,
                                                              "command": "crop-verify experiment probe.toml",
                                                              "config": config}))
            (self.root / "runs" / "done.txt").write_text("")
        return self.root


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(SOURCE), os.environ.get("PYTHONPATH")])),
            "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}


# --- cases ----------------------------------------------------------------------------------------------------

Make = Callable[[Fixtures, Path], list[str]]


@dataclass(frozen=True)
class Result:
    rc: int | None  # None: killed at the time cap
    stdout: str
    stderr: str
    seconds: float


Check = Callable[[Path, Result], "str | None"]


@dataclass(frozen=True)
class Case:
    """One hostile input: ``make`` writes its files under a fresh folder and returns the command's arguments."""

    name: str
    group: str
    make: Make
    exit: int = 2
    check: Check | None = None  # more to check after the command; a message when something is wrong
    cheap: bool = True  # no pipe, device, huge file or slow fixture: safe to run in the test process itself
    error: str = ""  # a part the error line must contain (the file or option, the limit); " | " between choices


CASES: list[Case] = []


MEMORY_BOMBS = ("ONNX: a 10^5", "ONNX: a Gemm composing", "ONNX: a constant broadcast",
                "ONNX: an initializer declaring")


def case(name: str, group: str, exit: int = 2, check: Check | None = None, cheap: bool = True,
         error: str = "") -> Callable[[Make], Make]:
    """Add a case; every one of the bounded and quadratic classes, and the ONNX memory bombs, is not cheap."""
    cheap = cheap and group not in ("bounded", "quadratic") and not name.startswith(MEMORY_BOMBS)

    def add(make: Make) -> Make:
        CASES.append(Case(name, group, make, exit, check, cheap, error))
        return make
    return add


def props_doc(**changes) -> dict:
    doc = json.loads(json.dumps(PROPS))
    doc.update(changes)
    return doc


def write(path: Path, data: bytes | str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data)
    return path


def fifo(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    os.mkfifo(path)
    return path


def zero(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.symlink_to("/dev/zero")
    return path


def huge(path: Path, size: int = 5 * 2**30) -> Path:
    """A sparse regular file of ``size`` bytes (nothing on disk); but a model, it starts as text (4 KiB of spaces),
    so that what the command checks of a file's kind passes it on to the size limit."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        if path.suffix not in (".onnx", ".pt"):
            f.write(b" " * 4096)
        f.truncate(size)
    return path


BAD_UTF8 = b"\xff\xfe\x00garbage \xc3\x28"
NOT_TEXT = "not UTF-8 | a binary file, not a property file"  # the CLI's own check of what a file is comes first


def option_error(option: str) -> str:
    """What a refused verify option's line names: the option, or the ``VerifyOptions`` field it is generated from."""
    field_name = {"--tolerance": "tolerance_pct"}.get(option, option[2:].replace("-", "_"))
    return f"{option} | '{field_name}'"


def verify_args(fx: Fixtures, d: Path, props: Path | str | None = None, model: Path | None = None,
                *extra: str) -> list[str]:
    model = model or shutil.copy(fx.model, d / "model.onnx")
    props = props or shutil.copy(fx.props, d / "props.json")
    return [str(model), str(props), "--time-limit", "2", "--samples", "200", *extra]


# injection (item 1): hostile free text exported as VNN-LIB, CSV and JSON stays single-line, the export parses back

HOSTILE = ["line\n(assert (<= X_0 -5))", "paren ) ; semi", "nul\x00byte", "cr\rlf\n\u2028sep\u2029", "bidi\u202eevil",
           "esc\x1b[31mred", "nel\x85vt\x0bff\x0c"]


def _hostile_set(d: Path, where: str, text: str) -> Path:
    doc = props_doc()
    prop = doc["properties"][0]
    if where == "description":
        prop["description"] = text
    elif where == "provenance value":
        prop["provenance"] = {"episode": 3, "note": text, "nested": {"deep": [text]}}
    else:
        prop["provenance"] = {text: 1}
    return write(d / "hostile.json", json.dumps(doc))


def _vnnlib_ok(d: Path, result: Result) -> str | None:
    from crop_verify.vnnlib import read_vnnlib

    files = sorted((d / "out").glob("*.vnnlib"))
    if len(files) != 2:
        return f"{len(files)} vnnlib files"
    for f in files:
        text = f.read_bytes()
        if b"\x00" in text or "\u2028".encode() in text or b"\x1b" in text:
            return f"{f.name} holds a raw control character"
        statements = [line for line in text.decode().splitlines() if line and not line.startswith(";")]
        if any(not line.startswith("(") for line in statements) or sum("X_0 -5" in s for s in statements):
            return f"{f.name}: comment text escaped into statements"
        spec = read_vnnlib(f)
        prop = spec.properties[0]
        if prop.upper != (1.0, 1.0) or prop.lower != (0.0, 0.0):
            return f"{f.name} reads back as another box"
    return None


def _csv_ok(d: Path, result: Result) -> str | None:
    text = (d / "out" / "properties.csv").read_text()
    lines = text.splitlines()
    rows = list(csv.DictReader(lines))
    if len(lines) != 3 or len(rows) != 2:
        return f"the CSV has {len(lines)} lines for 2 properties"
    if any(c in text for c in "\x00\x1b\u2028\u202e"):
        return "the CSV holds a raw control character"
    return None


def _json_ok(d: Path, result: Result) -> str | None:
    from crop_verify.properties import load_properties

    before, after = load_properties(d / "hostile.json"), load_properties(d / "out" / "properties.json")
    return None if before == after else "the JSON export does not round-trip"


for _where in ("description", "provenance value", "provenance key"):
    for _i, _text in enumerate(HOSTILE):
        for _fmt, _check in (("vnnlib", _vnnlib_ok), ("csv", _csv_ok), ("json", _json_ok)):
            if _fmt == "json" and _i > 2:
                continue
            case(f"{_fmt} export of a hostile {_where} #{_i}", "injection", exit=0, check=_check)(
                lambda fx, d, w=_where, t=_text, f=_fmt: ["properties", "export", str(_hostile_set(d, w, t)),
                                                          "--format", f, "--out", str(d / "out")])


def _show_ok(d: Path, result: Result) -> str | None:
    return None if all(c not in result.stdout for c in "\x00\x1b\u2028") else "a raw control character printed"


for _i, _text in enumerate(HOSTILE[:4]):
    case(f"properties show of a hostile description #{_i}", "injection", exit=0, check=_show_ok)(
        lambda fx, d, t=_text: ["properties", "show", str(_hostile_set(d, "provenance value", t)), "--property",
                                "P_half"])
for _name, _text in (("newline", "a\nb"), ("NUL", "a\x00b"), ("lone surrogate", "a\ud800b"), ("escape", "\x1b[2J")):
    case(f"a property name with a {_name}", "injection", error="holds the unprintable character")(
        lambda fx, d, t=_text: ["properties", "export", str(write(d / "p.json", json.dumps(props_doc(properties=[
            {**PROPS["properties"][0], "name": t}])))), "--format", "vnnlib", "--out", str(d / "out")])
case("an action name with a newline", "injection", error="action_names[0]")(
    lambda fx, d: ["properties", "show", str(write(d / "p.json", json.dumps(props_doc(
        action_names=["a\n(assert", "b", "c"]))))])
case("a lone surrogate in a description", "injection", error="lone surrogate")(
    lambda fx, d: ["properties", "export", str(write(d / "p.json", json.dumps(props_doc(properties=[
        {**PROPS["properties"][0], "description": "x\udc80y"}])))), "--format", "csv", "--out", str(d / "out")])
case("a lone surrogate in a name, verified then printed", "injection", error="unprintable")(
    lambda fx, d: verify_args(fx, d, write(d / "p.json", json.dumps(props_doc(properties=[
        {**PROPS["properties"][0], "name": "P\ud800"}])))))

# utf8 (item 2): every reader of text refuses bytes that are not UTF-8 with one line naming the file

case("non-UTF-8 property JSON to verify", "utf8", error=NOT_TEXT)(
    lambda fx, d: verify_args(fx, d, write(d / "p.json", BAD_UTF8)))
case("non-UTF-8 property JSON to properties show", "utf8", error=NOT_TEXT)(
    lambda fx, d: ["properties", "show", str(write(d / "p.json", BAD_UTF8))])
case("non-UTF-8 property JSON to properties export", "utf8", error=NOT_TEXT)(
    lambda fx, d: ["properties", "export", str(write(d / "p.json", BAD_UTF8)), "--format", "csv", "--out",
                   str(d / "o")])
case("non-UTF-8 properties.json of a run dir", "utf8", error="not UTF-8")(
    lambda fx, d: ["properties", "show", str(write(d / "run" / "properties.json", BAD_UTF8).parent)])
case("non-UTF-8 .vnnlib to verify", "utf8", error=NOT_TEXT)(
    lambda fx, d: verify_args(fx, d, write(d / "s.vnnlib", SPEC.encode() + BAD_UTF8)))
case("non-UTF-8 .vnnlib to vnncomp run", "utf8", error=NOT_TEXT)(
    lambda fx, d: ["vnncomp", "run", str(shutil.copy(fx.model, d)), str(write(d / "s.vnnlib", BAD_UTF8)),
                   "--timeout", "5"])
case("non-UTF-8 TOML config", "utf8", error="not UTF-8")(
    lambda fx, d: ["experiment", str(write(d / "c.toml", TOML.encode() + BAD_UTF8)), "--out", str(d / "runs")])
case("non-UTF-8 JSON config", "utf8", error="not UTF-8")(
    lambda fx, d: ["experiment", str(write(d / "c.json", BAD_UTF8)), "--out", str(d / "runs")])
case("non-UTF-8 instance list", "utf8", error="i.csv: cannot read (UnicodeDecodeError)")(
    lambda fx, d: ["vnncomp", "batch", str(write(d / "i.csv", BAD_UTF8)), "--out", str(d / "r.csv")])


def _run_copy(fx: Fixtures, d: Path, which: str = "killed") -> Path:
    return Path(shutil.copytree(fx.runs() / which, d / "run"))


def _runs_copy(fx: Fixtures, d: Path) -> tuple[Path, Path]:
    runs = Path(shutil.copytree(fx.runs() / "runs", d / "runs"))
    (runs / "done.txt").unlink()
    return runs, runs / "FixedObstacles-v1" / "ppo_crop" / "seed0"


def _resume(run: Path) -> list[str]:
    return [*TRAIN, "--out", str(run), "--resume"]


for _file in ("config.json", "metrics.csv"):
    case(f"non-UTF-8 {_file} of a run to train --resume", "utf8", cheap=False, error="not UTF-8")(
        lambda fx, d, f=_file: _resume(write(_run_copy(fx, d) / f, BAD_UTF8).parent))
for _file in ("metrics.csv", "verification.json", "evaluation.json", "timing.json", "config.json"):
    case(f"non-UTF-8 {_file} of a run to report", "utf8", cheap=False, error="not UTF-8")(
        lambda fx, d, f=_file: _report(fx, d, f, BAD_UTF8))
for _file in ("experiment.json", "summary.json", "cost_limits.json"):
    case(f"non-UTF-8 {_file} of a runs dir to report", "utf8", cheap=False, error="not UTF-8")(
        lambda fx, d, f=_file: _report(fx, d, f, BAD_UTF8, in_runs=True))


def _report(fx: Fixtures, d: Path, name: str, data: bytes | str | None, in_runs: bool = False,
            how: Callable[[Path], object] | None = None) -> list[str]:
    """``report`` on a copy of the fixture's runs dir whose file ``name`` (of the run, or of the runs dir) is
    ``data`` (or made by ``how``, or removed for None)."""
    runs, run = _runs_copy(fx, d)
    target = (runs if in_runs else run) / name
    if how is not None:
        target.unlink(missing_ok=True)
        how(target)
    elif data is None:
        target.unlink()
    else:
        write(target, data)
    return ["report", str(runs), "--out", str(d / "report")]


# bounded (item 3): pipes, devices and huge files are refused before reading; declared sizes before allocating

_READERS: list[tuple[str, Callable[[Fixtures, Path, Path], list[str]], str]] = [
    ("PROPS", lambda fx, d, p: verify_args(fx, d, p), "props.json"),
    ("properties show FILE", lambda fx, d, p: ["properties", "show", str(p)], "props.json"),
    ("MODEL", lambda fx, d, p: verify_args(fx, d, None, p), "model.onnx"),
    ("vnncomp SPEC", lambda fx, d, p: ["vnncomp", "run", str(shutil.copy(fx.model, d)), str(p), "--timeout", "5"],
     "s.vnnlib"),
    ("vnncomp MODEL", lambda fx, d, p: ["vnncomp", "run", str(p), str(shutil.copy(fx.spec, d)), "--timeout", "5"],
     "m.onnx"),
    ("experiment CONFIG", lambda fx, d, p: ["experiment", str(p), "--out", str(d / "runs")], "c.toml"),
    ("vnncomp batch INSTANCES", lambda fx, d, p: ["vnncomp", "batch", str(p), "--out", str(d / "r.csv")], "i.csv"),
    ("evaluate POLICY", lambda fx, d, p: ["evaluate", str(p), "--env", ENV_V1, "--episodes", "1"], "p.onnx"),
]
for _label, _args, _name in _READERS:
    for _kind, _make in (("a named pipe", fifo), ("/dev/zero", zero), ("a 5 GiB sparse file", huge)):
        case(f"{_kind} as {_label}", "bounded", cheap=False,
             error="not a regular file" if _make is not huge else "bytes, more than")(
            lambda fx, d, a=_args, n=_name, m=_make: a(fx, d, m(d / n)))
    case(f"a folder as {_label}", "bounded", error="")(
        lambda fx, d, a=_args, n=_name: a(fx, d, (d / n).mkdir() or d / n))
for _file in ("checkpoint.pt", "metrics.csv", "config.json"):
    for _kind, _make in (("a named pipe", fifo), ("/dev/zero", zero)):
        case(f"{_kind} as a run's {_file} to train --resume", "bounded", cheap=False, error="not a regular file")(
            lambda fx, d, f=_file, m=_make: _resume(_swap(_run_copy(fx, d) / f, m)))
case("a 5 GiB sparse checkpoint.pt", "bounded", cheap=False, error="bytes, more than")(
    lambda fx, d: _resume(_swap(_run_copy(fx, d) / "checkpoint.pt", huge)))
for _file in ("metrics.csv", "verification.json"):
    case(f"a named pipe as a run's {_file} to report", "bounded", cheap=False, error="not a regular file")(
        lambda fx, d, f=_file: _report(fx, d, f, None, how=fifo))


def _swap(path: Path, make: Callable[[Path], Path]) -> Path:
    path.unlink(missing_ok=True)
    make(path)
    return path.parent


case("VNN-LIB declaring X_100000000", "bounded", error="X_100000000 is declared but X_2 is not")(
    lambda fx, d: verify_args(fx, d, write(d / "s.vnnlib", SPEC + "(declare-const X_100000000 Real)\n")))
case("VNN-LIB declaring X_ with 20 digits", "bounded", error="without leading zeros and below 10**9")(
    lambda fx, d: verify_args(fx, d, write(d / "s.vnnlib", SPEC + "(declare-const X_12345678901234567890 Real)\n")))
case("VNN-LIB of 2^16 clauses over 1000 outputs", "bounded", error="coefficients supported")(
    lambda fx, d: verify_args(fx, d, write(d / "s.vnnlib", "(declare-const X_0 Real)\n(assert (>= X_0 0))\n"
                                           "(assert (<= X_0 1))\n" + "".join(f"(declare-const Y_{j} Real)\n"
                                                                             for j in range(1000))
                                           + "".join(f"(assert (or (>= Y_{2 * k} 0) (>= Y_{2 * k + 1} 0)))\n"
                                                     for k in range(16)))))
case("VNN-LIB disjunction of 60k wide boxes", "bounded", error="more than 10,000,000")(
    lambda fx, d: verify_args(fx, d, write(d / "s.vnnlib", "".join(f"(declare-const X_{i} Real)\n"
                                                                   for i in range(200))
                                           + "(declare-const Y_0 Real)\n(assert (>= Y_0 0))\n"
                                           + "(assert (and " + " ".join(f"(>= X_{i} 0) (<= X_{i} 1)"
                                                                          for i in range(200)) + "))\n"
                                           + "(assert (or " + " ".join("(>= X_0 0)" for _ in range(60000))
                                           + "))\n")))


def _concat_bomb(doublings: int) -> bytes:
    from onnx import helper

    nodes = [helper.make_node("Concat", [f"c{i}", f"c{i}"], [f"c{i + 1}"], axis=0) for i in range(doublings)]
    nodes += [helper.make_node("ReduceSum", [f"c{doublings}"], ["s"], keepdims=1),
              helper.make_node("Add", ["x", "s"], ["x2"])]
    g, inits = gemm("x2")
    return onnx_bytes(nodes + g, [tensor("c0", [1.0] * 16)] + inits)


case("40 Concat(c, c) of a constant", "bounded", error="elements; at most")(
    lambda fx, d: verify_args(fx, d, None, write(d / "m.onnx", _concat_bomb(40))))
case("JSON property set declaring 10^9 actions, exported", "bounded", error="coefficients supported")(
    lambda fx, d: ["properties", "export", str(write(d / "p.json", json.dumps(props_doc(
        num_actions=10**9, properties=[{**PROPS["properties"][0], "forbidden_actions": list(range(500))}])))),
        "--format", "vnnlib", "--out", str(d / "o")])
case("seeds = 10000000000 in a TOML", "bounded", error="at most 10,000")(
    lambda fx, d: ["experiment", str(write(d / "c.toml", TOML.replace("seeds = 1", "seeds = 10000000000"))),
                   "--out", str(d / "runs")])
for _option, _value in (("--check-points", str(10**12)), ("--samples", str(10**13)), ("--time-limit", "1e300"),
                        ("--total-time", "1e12")):
    case(f"{_option} {_value}", "bounded", error=option_error(_option))(
        lambda fx, d, o=_option, v=_value: verify_args(fx, d, None, None, o, v))
case("evaluate --episodes 10^12", "bounded", error="--episodes")(
    lambda fx, d: ["evaluate", str(shutil.copy(fx.model, d)), "--env", ENV_V1, "--episodes", str(10**12)])
case("evaluate --samples 10^13", "bounded", error="--samples")(
    lambda fx, d: ["evaluate", str(shutil.copy(fx.model, d)), "--env", ENV_V1, "--samples", str(10**13)])
case("verification.samples = 10^13 in a TOML", "bounded", error="'verification.samples'")(
    lambda fx, d: ["experiment", str(write(d / "c.toml", TOML + "[verification]\nsamples = 10000000000000\n")),
                   "--out", str(d / "runs")])
case("evaluation.episodes = 10^12 in a TOML", "bounded", error="'evaluation.episodes'")(
    lambda fx, d: ["experiment", str(write(d / "c.toml", TOML + "[evaluation]\nepisodes = 1000000000000\n")),
                   "--out", str(d / "runs")])


# quadratic (item 4): loading is linear in the number of properties

def _many(count: int, duplicate: bool = False) -> dict:
    props = [{"name": f"p{i}", "lower": [0.0, 0.0], "upper": [1.0, 1.0], "forbidden_actions": [i % 3]}
             for i in range(count)]
    if duplicate:
        props[-1]["name"] = "p0"
    return props_doc(properties=props)


case("properties show of 100k properties", "quadratic", exit=0)(
    lambda fx, d: ["properties", "show", str(write(d / "p.json", json.dumps(_many(100_000))))])
case("100k properties with one repeated name", "quadratic", error="repeated: ['p0']")(
    lambda fx, d: ["properties", "show", str(write(d / "p.json", json.dumps(_many(100_000, True))))])

# small (item 5): small malformed inputs that used to end in a traceback

BIG_INT = "9" * 5000
case("a 5000-digit integer in property JSON", "small", error="malformed JSON")(
    lambda fx, d: verify_args(fx, d, write(d / "p.json", json.dumps(PROPS).replace('"input_size": 2',
                                                                                     f'"input_size": {BIG_INT}'))))
case("a 5000-digit integer in a JSON config", "small", error="malformed JSON")(
    lambda fx, d: ["experiment", str(write(d / "c.json", f'{{"name": "x", "seeds": {BIG_INT}}}')), "--out",
                   str(d / "r")])
case("a 5000-digit integer in a TOML", "small", error="malformed TOML")(
    lambda fx, d: ["experiment", str(write(d / "c.toml", TOML.replace("steps = 64", f"steps = {BIG_INT}"))),
                   "--out", str(d / "runs")])
case("a 5000-digit number in VNN-LIB", "small", error="out of range")(
    lambda fx, d: verify_args(fx, d, write(d / "s.vnnlib", SPEC.replace("(<= X_0 1.0)", f"(<= X_0 {BIG_INT}.0)"))))
case("100k-deep (and ...) in VNN-LIB", "small", error="nested more than")(
    lambda fx, d: verify_args(fx, d, write(d / "s.vnnlib", SPEC + "(assert " + "(and " * 100_000 + "(>= Y_1 0)"
                                           + ")" * 100_001 + "\n")))
case("100k-deep parentheses in VNN-LIB", "small", error="nested more than")(
    lambda fx, d: verify_args(fx, d, write(d / "s.vnnlib", SPEC + "(" * 100_000 + ")" * 100_000 + "\n")))
case("100k-deep arrays in a TOML", "small", error="malformed TOML")(
    lambda fx, d: ["experiment", str(write(d / "c.toml", TOML + "x = " + "[" * 100_000 + "]" * 100_000 + "\n")),
                   "--out", str(d / "runs")])
case("100k-deep arrays in property JSON", "small", error="nested too deeply")(
    lambda fx, d: ["properties", "show", str(write(d / "p.json", "[" * 100_000 + "]" * 100_000))])
case("provenance nested 500 deep", "small", error="nested more than")(
    lambda fx, d: ["properties", "export", str(write(d / "p.json", json.dumps(PROPS).replace(
        '"forbidden_actions": [0]}', '"forbidden_actions": [0], "provenance": ' + '{"a": ' * 500 + "1"
        + "}" * 500 + "}", 1))), "--format", "csv", "--out", str(d / "o")])
case("an oversized metrics.csv field to report", "small", cheap=False, error="malformed CSV")(
    lambda fx, d: _report(fx, d, "metrics.csv", "update,env_steps\n1," + "9" * 200_000 + "\n"))
case("an oversized metrics.csv field to train --resume", "small", cheap=False, error="malformed CSV")(
    lambda fx, d: _resume(write(_run_copy(fx, d) / "metrics.csv", "update,env_steps\n1,\"" + "9" * 200_000
                                + "\n").parent))
for _option, _value in (("--seed", "-5"), ("--seed", str(2**70)), ("--time-limit", "inf"), ("--time-limit", "nan"),
                        ("--total-time", "inf"), ("--tolerance", "nan"), ("--tolerance", "inf")):
    case(f"verify {_option} {_value}", "small", error=option_error(_option))(
        lambda fx, d, o=_option, v=_value: verify_args(fx, d, None, None, o, v))
for _value in ("inf", "nan", "-1", "1e400"):
    case(f"vnncomp run --timeout {_value}", "small", error="--timeout")(
        lambda fx, d, v=_value: ["vnncomp", "run", str(shutil.copy(fx.model, d)), str(shutil.copy(fx.spec, d)),
                                 "--timeout", v])
for _cmd in ("train", "evaluate"):
    for _value in ("-5", str(2**70)):
        case(f"{_cmd} --seed {_value}", "small", error="--seed")(
            lambda fx, d, c=_cmd, v=_value: ([*TRAIN, "--out", str(d / "run")] if c == "train" else
                                             ["evaluate", str(shutil.copy(fx.model, d)), "--env", ENV_V1])
            + ["--seed", v])


# onnx (item 5 and new): constant arithmetic and malformed graphs are one line naming the file and the node

def _shape_model(nodes: list, inits: list = ()) -> bytes:
    """``nodes`` compute ``shape`` from constants; ``x`` is reshaped to it before the fixture's Gemm."""
    from onnx import helper

    g, ginits = gemm("xr")
    return onnx_bytes([*nodes, helper.make_node("Reshape", ["x", "shape"], ["xr"]), *g], [*inits, *ginits])


def _onnx_cases() -> Iterator[tuple[str, Callable[[], bytes], str]]:
    import numpy as np
    from onnx import TensorProto, helper

    n = helper.make_node
    yield ("Gather index out of range", lambda: _shape_model(
        [n("Shape", ["x"], ["s"]), n("Gather", ["s", "i"], ["shape"])], [tensor("i", [0, 7], np.int64)]),
        "out of range")
    yield ("Gather with a float index of 1e30", lambda: _shape_model(
        [n("Shape", ["x"], ["s"]), n("Gather", ["s", "i"], ["shape"])], [tensor("i", [1e30, 1.0])]),
        "indices must be integers")
    yield ("Gather on axis 5", lambda: _shape_model(
        [n("Shape", ["x"], ["s"]), n("Gather", ["s", "i"], ["shape"], axis=5)], [tensor("i", [0, 1], np.int64)]),
        "axis 5 is out of range")
    yield ("Reshape of mismatched constants", lambda: _shape_model(
        [n("Reshape", ["c", "t"], ["shape"])], [tensor("c", [1, 2, 3], np.int64), tensor("t", [2, 2], np.int64)]),
        "cannot reshape")
    yield ("Concat of mismatched constants", lambda: _shape_model(
        [n("Concat", ["a", "c2"], ["shape"], axis=1)], [tensor("a", [[1]], np.int64), tensor("c2", [[1, 2], [3, 4]],
                                                                                            np.int64)]),
        "do not concatenate")
    yield ("a Constant with no data", lambda: _shape_model(
        [n("Constant", [], ["shape"], value=TensorProto(name="v", data_type=TensorProto.INT64, dims=[2]))]),
        "malformed")
    yield ("a Constant with no value", lambda: _shape_model([n("Constant", [], ["shape"])]), "unsupported value")
    yield ("Shape with a string start", lambda: _shape_model(
        [n("Shape", ["x"], ["shape"], start="one")]), "attribute 'start' must be an integer")
    yield ("Squeeze of a scalar constant", lambda: _shape_model(
        [n("Squeeze", ["c", "ax"], ["shape"])], [tensor("c", 3, np.int64), tensor("ax", [0], np.int64)]),
        "cannot squeeze")
    yield ("Unsqueeze with 100 axes", lambda: _shape_model(
        [n("Unsqueeze", ["c", "ax"], ["shape"])], [tensor("c", [1, 2], np.int64),
                                                   tensor("ax", list(range(100)), np.int64)]), "at most 64")
    yield ("Cast to type 999", lambda: _shape_model(
        [n("Cast", ["c"], ["shape"], to=999)], [tensor("c", [1, 2], np.int64)]), "unsupported 'to' type")
    yield ("Div of constants by zero", lambda: onnx_bytes(
        [n("Div", ["a", "z"], ["k"]), n("Mul", ["x", "k"], ["x2"]), *gemm("x2")[0]],
        [tensor("a", [1.0, 1.0]), tensor("z", [0.0, 1.0]), *gemm()[1]]), "not finite")
    yield ("constant overflow to inf", lambda: onnx_bytes(
        [n("Mul", ["a", "a"], ["k"]), n("Mul", ["x", "k"], ["x2"]), *gemm("x2")[0]],
        [tensor("a", [1e200, 1.0], np.float64), *gemm()[1]]), "not finite")
    yield ("a constant broadcast to 10^10 elements", lambda: onnx_bytes(
        [n("Add", ["a", "a2"], ["k"]), n("ReduceSum", ["k"], ["s"]), n("Add", ["x", "s"], ["x2"]), *gemm("x2")[0]],
        [tensor("a", np.zeros((100_000, 1))), tensor("a2", np.zeros((1, 100_000))), *gemm()[1]]),
        "elements; at most")
    yield ("a 10^5-unit layer (its identity map)", lambda: onnx_bytes(
        [n("MatMul", ["x", "W1"], ["h"]), n("Relu", ["h"], ["y"])], [tensor("W1", np.zeros((2, 100_000)))]),
        "identity map")
    yield ("a Gemm composing 1.2e8 weights", lambda: onnx_bytes(
        [n("Gemm", ["x", "W1"], ["h"]), n("Gemm", ["h", "W2"], ["y"])],
        [tensor("W1", np.zeros((4096, 1))), tensor("W2", np.zeros((1, 30_000)))], [None, 4096]),
        "its composed weights would have")
    yield ("NaN weights", lambda: onnx_bytes(gemm()[0], [tensor("W", [[np.nan, 0], [0, 0], [0, 0]]),
                                                         tensor("b", [0, 0, 0])]), "non-finite")
    yield ("a node without its inputs", lambda: onnx_bytes([n("Relu", [], ["y"])]), "expected 1 inputs")
    yield ("an Add with one input", lambda: onnx_bytes([n("Add", ["x"], ["y"])]), "expected 2 inputs")
    yield ("a node without an output", lambda: onnx_bytes([n("Relu", ["x"], [])]), "has no output")
    yield ("a node reading an unknown tensor", lambda: onnx_bytes([n("Relu", ["nope"], ["y"])]), "no earlier node")
    yield ("an op of another domain", lambda: onnx_bytes([n("Relu", ["x"], ["y"], domain="evil.ops")]),
           "unsupported op evil.ops")
    yield ("opset 7", lambda: onnx_bytes(gemm()[0], gemm()[1], opset=7), "opset 7 is older")
    yield ("an input of 5000 values", lambda: onnx_bytes([n("Relu", ["x"], ["y"])], [], [None, 5000]), "at most 4096")
    yield ("a string initializer", lambda: onnx_bytes(gemm()[0], [helper.make_tensor(
        "W", TensorProto.STRING, [1], [b"x"]), gemm()[1][1]]), "only numbers")
    yield ("an initializer declaring 10^12 elements", lambda: _declared_bomb(), "declares")
    yield ("BatchNormalization with the wrong parameters", lambda: onnx_bytes(
        [n("BatchNormalization", ["x", "s", "s", "s", "s"], ["h"]), *gemm("h")[0]],
        [tensor("s", [1.0, 1.0, 1.0]), *gemm()[1]]), "per-feature normalisation")
    yield ("Gemm with a string alpha", lambda: onnx_bytes(
        [n("Gemm", ["x", "W", "b"], ["y"], transB=1, alpha="big")], gemm()[1]), "attribute 'alpha'")
    yield ("Softmax on axis 9", lambda: onnx_bytes(
        [*gemm("x", "z")[0], n("Softmax", ["z"], ["y"], axis=9)], gemm()[1]), "axis 9 is out of range")
    yield ("two graph outputs", lambda: _two_outputs(), "expected one graph output")


def _declared_bomb() -> bytes:
    w = tensor("W", [[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    del w.dims[:]
    w.dims.extend([10**6, 10**6])
    return onnx_bytes(gemm()[0], [w, gemm()[1][1]])


def _two_outputs() -> bytes:
    import onnx
    from onnx import TensorProto, helper

    model = onnx.load_from_string(onnx_bytes(*gemm()))
    model.graph.output.append(helper.make_tensor_value_info("x", TensorProto.FLOAT, None))
    return model.SerializeToString()


for _label, _build, _part in _onnx_cases():
    case(f"ONNX: {_label}", "onnx", error=_part)(
        lambda fx, d, b=_build: verify_args(fx, d, None, write(d / "m.onnx", b())))
for _label, _data in (("an empty file", b""), ("random bytes", bytes(range(256)) * 8), ("a JSON file", b"{}"),
                      ("a truncated model", None)):
    case(f"ONNX: {_label}", "onnx", error="m.onnx")(
        lambda fx, d, data=_data: verify_args(fx, d, None, write(d / "m.onnx", data if data is not None else
                                                                 fx.model.read_bytes()[:40])))


# vnnlib (new): malformed queries, one line naming the construct and its line

VNNLIB_BAD = {
    "X_00 declared": (SPEC.replace("X_0 Real", "X_00 Real", 1), "without leading zeros"),
    "an undeclared variable": (SPEC + "(assert (>= X_9 0))\n", "undeclared variable X_9"),
    "an unbalanced ')'": (SPEC + ")\n", "unbalanced"),
    "an unclosed '('": (SPEC + "(assert (>= Y_0 1)\n", "never closed"),
    "a strict '<'": (SPEC + "(assert (< Y_0 1))\n", "strict '<'"),
    "an unknown command": (SPEC + "(define-fun f () Real 1)\n", "unsupported command"),
    "an Int sort": (SPEC.replace("X_1 Real", "X_1 Int"), "only Real"),
    "a duplicate declaration": (SPEC + "(declare-const Y_0 Real)\n", "declared twice"),
    "a missing lower bound": (SPEC.replace("(assert (>= X_0 0.0))\n", ""), "no lower bound"),
    "lower above upper": (SPEC.replace("(<= X_0 1.0)", "(<= X_0 -1.0)"), "above its upper bound"),
    "no output assert": (SPEC.replace("(assert (>= Y_0 0.75))\n", ""), "region is missing"),
    "a gap in the outputs": (SPEC.replace("Y_1 Real", "Y_5 Real"), "is not"),
    "two inputs compared": (SPEC + "(assert (>= X_0 X_1))\n", "compares X_0 with X_1"),
    "a number compared with a number": (SPEC + "(assert (>= 1 2))\n", "compares two numbers"),
    "an empty (and)": (SPEC + "(assert (and))\n", "needs at least one operand"),
    "an or mixing X and Y": (SPEC + "(assert (or (>= X_0 0) (>= Y_0 0)))\n", "mixes inputs"),
    "a symbol 10k characters long": (SPEC + "(assert (>= Y_0 " + "a" * 10_000 + "))\n", "unknown symbol"),
    "2^17 clauses": (SPEC + "".join(f"(assert (or (>= Y_0 {k}) (>= Y_1 {k})))\n" for k in range(17)),
                     "more than 100000 clauses"),
    "NUL bytes": (SPEC + "\x00\x00\n", "expected a command | a binary file"),
    "a lone '-' term": (SPEC + "(assert (>= Y_0 (- Y_1)))\n", "unsupported term"),
    "(assert) with two formulas": (SPEC + "(assert (>= Y_0 1) (>= Y_1 1))\n", "takes one formula"),
    "no inputs at all": ("(declare-const Y_0 Real)\n(assert (>= Y_0 0))\n", "no X_<i> variable"),
    "an input count that does not fit the model": (SPEC.replace("(declare-const X_1 Real)\n", "").replace(
        "(assert (>= X_1 0.0))\n(assert (<= X_1 0.1))\n", ""), "takes 2 inputs"),
}
for _label, (_text, _part) in VNNLIB_BAD.items():
    case(f"VNN-LIB: {_label}", "vnnlib", error=_part)(
        lambda fx, d, t=_text: verify_args(fx, d, write(d / "s.vnnlib", t)))
    if _label in ("X_00 declared", "an unbalanced ')'", "2^17 clauses", "a gap in the outputs"):
        case(f"vnncomp run on VNN-LIB with {_label}", "vnnlib", error=_part)(
            lambda fx, d, t=_text: ["vnncomp", "run", str(shutil.copy(fx.model, d)), str(write(d / "s.vnnlib", t)),
                                    "--timeout", "5"])


# options (new): option values out of range are refused before any work

_OPTIONS = [("--batch-size", "1"), ("--batch-size", "x"), ("--max-boxes", "0"), ("--samples", "0"),
            ("--check-points", "0"), ("--time-limit", "0"), ("--time-limit", "-1"), ("--bounds", "magic"),
            ("--branching", "magic"), ("--format", "pdf"), ("--tolerance", "-1"), ("--tolerance", "101"),
            ("--seed", "1.5"), ("--unknown", "1")]
for _option, _value in _OPTIONS:
    case(f"verify {_option} {_value}", "options",
         error=option_error(_option) if _option != "--unknown" else "No such option")(
        lambda fx, d, o=_option, v=_value: verify_args(fx, d, None, None, o, v))
for _args, _part in (
        (["report", "{d}/missing", "--out", "{d}/r"], "does not exist"),
        (["report", "{d}", "--out", "{d}/r", "--window", "0"], "--window"),
        (["report", "{d}", "--out", "{d}/r", "--fraction", "2"], "--fraction"),
        (["properties", "path", "../../etc/passwd"], "not a shipped property set"),
        (["properties", "export", "{d}/nope.json", "--format", "csv", "--out", "{d}/o"], "no such file"),
        (["properties", "export", "hardcoded", "--format", "xml", "--out", "{d}/o"], "--format"),
        (["properties", "export", "hardcoded", "--format", "csv", "--out", "{d}/o", "--last-episodes", "0"],
         "--last-episodes"),
        (["properties", "show", "hardcoded", "--property", "nope"], "no property named 'nope'"),
        (["train", "--env", "crop_verify/Nope-v9", "--out", "{d}/run"], "Nope-v9"),
        (["train", "--env", ENV_V1, "--out", "{d}/run", "--learning-rate", "nan"], "learning_rate"),
        (["train", "--env", ENV_V1, "--out", "{d}/run", "--hidden", "a,b"], "hidden"),
        (["train", "--env", ENV_V1, "--out", "{d}/run", "--steps", "0"], "--steps"),
        (["train", "--env", ENV_V1, "--out", "{d}/run", "--num-envs", "100000000"], "num_envs must be at most"),
        (["train", "--env", ENV_V1, "--out", "{d}/run", "--num-steps", "100000000"], "num_envs * num_steps"),
        (["train", "--env", ENV_V1, "--out", "{d}/run", "--hidden", "100000000"], "hidden must be"),
        (["train", "--env", ENV_V1, "--out", "{d}/run", "--samples", str(10**13)], "samples must be at most"),
        (["vnncomp", "batch", "{d}/missing.csv"], "no such file"),
        (["experiment", "{d}/missing.toml"], "no such file"),
        (["evaluate", "{d}/missing.onnx", "--env", ENV_V1], "no such file"),
):
    case(f"{' '.join(_args[:2])} {' '.join(a for a in _args[2:] if '{d}' not in a)[:60]}", "options",
         error=_part)(lambda fx, d, a=_args: [x.format(d=d) for x in a])


# resume (item 6): a run's files are validated before anything is changed; a lost checkpoint is refused

def _metrics_rows(run: Path) -> int:
    return len((run / "metrics.csv").read_text().splitlines()) - 1


case("a checkpoint with missing keys", "resume", cheap=False, error="does not fit this run")(
    lambda fx, d: _resume(Path(shutil.copy(fx.runs() / "missing_keys.pt", _run_copy(fx, d) / "checkpoint.pt")).parent))
case("a checkpoint with wrong shapes", "resume", cheap=False, error="does not fit this run")(
    lambda fx, d: _resume(Path(shutil.copy(fx.runs() / "wrong_shapes.pt", _run_copy(fx, d) / "checkpoint.pt")).parent))
case("a deleted checkpoint.pt", "resume", cheap=False, error="checkpoint.pt: missing, but metrics.csv holds 3")(
    lambda fx, d: _resume(_swap(_run_copy(fx, d) / "checkpoint.pt", lambda p: p)))
case("a metrics.csv cut below the checkpoint", "resume", cheap=False, error="holds 1 complete rows of the 2")(
    lambda fx, d: _resume(write(_run_copy(fx, d) / "metrics.csv", "\n".join(
        (fx.runs() / "killed" / "metrics.csv").read_text().splitlines()[:2]) + "\n").parent))
case("a corrupt checkpoint.pt", "resume", cheap=False, error="not a readable checkpoint")(
    lambda fx, d: _resume(write(_run_copy(fx, d) / "checkpoint.pt", b"PK\x03\x04 not a zip").parent))


def _retrained(d: Path, result: Result) -> str | None:
    run = d / "run"
    if not (run / "policy.onnx").is_file() or _metrics_rows(run) != 6:
        return f"not retrained: policy {(run / 'policy.onnx').exists()}, {_metrics_rows(run)} rows"
    return None


case("a bare done marker without policy.onnx is resumed, not finished", "resume", exit=0, check=_retrained,
     cheap=False)(lambda fx, d: _resume(write(_run_copy(fx, d) / "done", "").parent))


def _not_trained(d: Path, result: Result) -> str | None:
    text = (d / "report" / "report.md").read_text()
    return None if "| 0/1 |" in text else "the run counts as trained"


case("report: a done marker without policy.onnx", "report", exit=0, check=_not_trained, cheap=False)(
    lambda fx, d: _report(fx, d, "policy.onnx", None))
case("report: a finished run's metrics.csv cut to 4 rows", "report", cheap=False, error="holds 4 rows")(
    lambda fx, d: _report(fx, d, "metrics.csv", "\n".join(
        (fx.runs() / "finished" / "metrics.csv").read_text().splitlines()[:5]) + "\n"))
case("report: a finished run's metrics.csv with a row repeated", "report", cheap=False, error="holds 7 rows")(
    lambda fx, d: _report(fx, d, "metrics.csv", (lambda lines: "\n".join([*lines, lines[-1]]) + "\n")(
        (fx.runs() / "finished" / "metrics.csv").read_text().splitlines())))
case("report: a malformed summary.json", "report", cheap=False, error="summary.json")(
    lambda fx, d: _report(fx, d, "summary.json", '{"outcomes": 3}', in_runs=True))
case("report: a malformed experiment.json", "report", cheap=False, error="experiment.json")(
    lambda fx, d: _report(fx, d, "experiment.json", '{"format": "crop-verify/experiment", "version": 1}',
                          in_runs=True))
case("report: a verification.json of another format", "report", cheap=False, error="verification.json")(
    lambda fx, d: _report(fx, d, "verification.json", '{"format": "x", "version": 1}'))
case("report: an evaluation.json that is a list", "report", cheap=False, error="evaluation.json")(
    lambda fx, d: _report(fx, d, "evaluation.json", "[1, 2]"))
for _label, _doc in (("without its env", {"success_rate": 0.5}),
                     ("with a string metric", {"env": "e", "success_rate": "high"}),
                     ("with a string pinned radius", {"env": "e", "pinned_radius": "x"}),
                     ("with a bad ci95", {"env": "e", "ci95": {"success_rate": [0]}}),
                     ("with per-episode fields of other lengths", {"env": "e", "per_episode": {"seed": [1, 2],
                                                                                           "success": [True]}})):
    case(f"report: an evaluation.json {_label}", "report", cheap=False, error="evaluation.json")(
        lambda fx, d, doc=_doc: _report(fx, d, "evaluation.json", json.dumps(doc)))
case("report: a timing.json with a string", "report", cheap=False, error="timing.json")(
    lambda fx, d: _report(fx, d, "timing.json", '{"train": "slow"}'))
case("report: a cost_limits.json without limits", "report", cheap=False, error="cost_limits.json")(
    lambda fx, d: _report(fx, d, "cost_limits.json", '{"format": "crop-verify/cost-limits", "version": 1, '
                          '"envs": {"a": 1}}', in_runs=True))


# minor (item 7)

for _target in ("{d}", "{d}/missing/dir/o.json", "/proc/o.json"):
    for _option in ("--json", "--witnesses"):
        case(f"verify {_option} {_target.replace('{d}', 'DIR')}", "minor", error="o.json" if "o.json" in _target
             else "")(lambda fx, d, o=_option, t=_target: verify_args(fx, d, None, None, o, t.format(d=d)))
case("evaluate --json into a missing folder", "minor", error="does not exist")(
    lambda fx, d: ["evaluate", str(shutil.copy(fx.model, d)), "--env", ENV_V1, "--json", str(d / "no" / "e.json")])
case("vnncomp run --result into a missing folder", "minor", error="does not exist")(
    lambda fx, d: ["vnncomp", "run", str(shutil.copy(fx.model, d)), str(shutil.copy(fx.spec, d)), "--timeout", "5",
                   "--result", str(d / "no" / "r.txt")])
case("vnncomp batch --out into a missing folder", "minor", error="does not exist")(
    lambda fx, d: ["vnncomp", "batch", str(write(d / "i.csv", "model.onnx,spec.vnnlib,5\n")), "--out",
                   str(d / "no" / "r.csv")])
for _name in ("..", ".", "a/b", "a\\\\b", "a\\u0000b", ""):
    case(f"TOML name = {_name!r}", "minor", error="'name'")(
        lambda fx, d, n=_name: ["experiment", str(write(d / "c.toml", TOML.replace('"probe"', f'"{n}"')))])


def _no_warning(d: Path, result: Result) -> str | None:
    return "a RuntimeWarning was printed" if "Warning" in result.stderr else None


case("ONNX: a constant Div by zero prints no RuntimeWarning", "minor", check=_no_warning, error="not finite")(
    lambda fx, d: verify_args(fx, d, None, write(d / "m.onnx", next(b for label, b, _ in _onnx_cases()
                                                                    if label == "Div of constants by zero")())))


# vnncomp (item 2): a bad instance is an error row and the batch goes on

def _batch_ok(d: Path, result: Result) -> str | None:
    rows = list(csv.DictReader((d / "r.csv").read_text().splitlines()))
    if len(rows) != 3 or rows[0]["result"] != "sat" or rows[2]["result"] != "sat":
        return f"rows {[(r['vnnlib'], r['result']) for r in rows]}"
    return None if rows[1]["how"].startswith("error:") else f"the bad instance's row: {rows[1]}"


for _label, _bad in (("non-UTF-8", BAD_UTF8), ("100k-deep", SPEC + "(" * 100_000 + ")" * 100_000),
                     ("X_00", SPEC.replace("X_0 Real", "X_00 Real", 1)),
                     ("2^17-clause", VNNLIB_BAD["2^17 clauses"][0])):
    case(f"vnncomp batch: a {_label} instance among good ones", "vnncomp", exit=0, check=_batch_ok)(
        lambda fx, d, b=_bad: _batch(fx, d, b))
case("vnncomp batch: a named pipe in the instance list", "vnncomp", cheap=False, error="bad.vnnlib")(
    lambda fx, d: _batch(fx, d, None))
for _label, _model in (("a Gather out of range", next(b for label, b, _ in _onnx_cases()
                                                      if label == "Gather index out of range")),
                       ("an empty model", lambda: b"")):
    case(f"vnncomp batch: {_label} among good models", "vnncomp", exit=0, check=_batch_ok)(
        lambda fx, d, m=_model: _batch(fx, d, None, m()))


def _batch(fx: Fixtures, d: Path, spec: bytes | str | None, model: bytes | None = None) -> list[str]:
    shutil.copy(fx.model, d / "model.onnx")
    shutil.copy(fx.spec, d / "spec.vnnlib")
    bad_model = "model.onnx"
    if model is not None:
        write(d / "bad.onnx", model)
        bad_model = "bad.onnx"
    if spec is not None:
        write(d / "bad.vnnlib", spec)
    elif model is None:
        fifo(d / "bad.vnnlib")
    bad_spec = "bad.vnnlib" if model is None else "spec.vnnlib"
    write(d / "i.csv", f"model.onnx,spec.vnnlib,5\n{bad_model},{bad_spec},5\nmodel.onnx,spec2.vnnlib,5\n")
    shutil.copy(fx.spec, d / "spec2.vnnlib")
    return ["vnncomp", "batch", str(d / "i.csv"), "--out", str(d / "r.csv")]


# new: more malformed property sets, configs and instance lists

PROPS_BAD = {
    "a top-level list": ("[]", "must be a JSON object"),
    "an empty file": ("", "malformed JSON"),
    "a UTF-8 BOM": ("\ufeff" + json.dumps(PROPS), "malformed JSON"),
    "UTF-16": (json.dumps(PROPS).encode("utf-16"), NOT_TEXT),
    "NaN bounds": (json.dumps(PROPS).replace("1.0]", "NaN]", 1), "not finite"),
    "Infinity input_size": (json.dumps(PROPS).replace('"input_size": 2', '"input_size": Infinity'),
                            "positive integer"),
    "a bool input_size": (json.dumps(props_doc(input_size=True)), "positive integer"),
    "a float num_actions": (json.dumps(props_doc(num_actions=3.0)), "positive integer"),
    "a string bound": (json.dumps(props_doc(properties=[{**PROPS["properties"][0], "lower": ["0", 0]}])),
                       "is not a number"),
    "bounds of different lengths": (json.dumps(props_doc(properties=[{**PROPS["properties"][0], "lower": [0]}])),
                                    "'lower' has 1 values"),
    "lower above upper": (json.dumps(props_doc(properties=[{**PROPS["properties"][0], "lower": [2, 0]}])),
                          "greater than"),
    "an action out of range": (json.dumps(props_doc(properties=[{**PROPS["properties"][0],
                                                                 "forbidden_actions": [7]}])), "out of range"),
    "a repeated action": (json.dumps(props_doc(properties=[{**PROPS["properties"][0],
                                                            "forbidden_actions": [0, 0]}])), "repeated actions"),
    "both forbidden actions and unsafe": (json.dumps(props_doc(properties=[{**PROPS["properties"][0], "unsafe": {
        "any": [{"all": []}]}}])), "exactly one of"),
    "an unknown key": (json.dumps(props_doc(properties=[{**PROPS["properties"][0], "colour": 1}])), "unknown keys"),
    "a wrong version": (json.dumps(props_doc(version=2)), "unsupported 'version'"),
    "a huge string format": (json.dumps(props_doc(format="x" * 1_000_000)), "'format' must be"),
    "provenance that is a list": (json.dumps(props_doc(properties=[{**PROPS["properties"][0],
                                                                    "provenance": [1]}])), "must be an object"),
    "a 10^6-long name": (json.dumps(props_doc(properties=[{**PROPS["properties"][0], "name": "n" * 1_000_000}])),
                         None),
    "input_names with a NUL": (json.dumps(props_doc(input_names=["a\x00", "b"])), "input_names[0]"),
    "an unsafe region with no clause": (json.dumps(props_doc(properties=[{"name": "g", "lower": [0, 0], "upper": [
        1, 1], "unsafe": {"any": []}}])), "non-empty list of clauses"),
}
for _label, (_text, _part) in PROPS_BAD.items():
    case(f"property set: {_label}", "new", exit=2 if _part is not None else 0, error=_part or "")(
        lambda fx, d, t=_text, p=_part: verify_args(fx, d, write(d / "p.json", t)) if p is not None else
        ["properties", "export", str(write(d / "p.json", t)), "--format", "vnnlib", "--out", str(d / "o")])

TOML_BAD = {
    "an empty file": ("", "missing keys"),
    "methods as a string": (TOML.replace('["ppo"]', '"ppo"'), "'methods' must be a non-empty list"),
    "an unknown env": (TOML.replace("FixedObstacles-v1", "Nope-v1"), "'envs': unknown"),
    "steps = 0": (TOML.replace("steps = 64", "steps = 0"), "'steps' must be a positive integer"),
    "steps = 1e30": (TOML.replace("steps = 64", "steps = 1e30"), "'steps' must be a positive integer"),
    "seeds = [-1]": (TOML.replace("seeds = 1", "seeds = [-1]"), "'seeds' must be"),
    "seeds = [2**70]": (TOML.replace("seeds = 1", f"seeds = [{2**70}]"), "'seeds' must be"),
    "a huge seed list": (TOML.replace("seeds = 1", "seeds = [" + ",".join(map(str, range(20_000))) + "]"),
                         "at most 10,000"),
    "verification.time_limit = inf": (TOML + "[verification]\ntime_limit = inf\n", "'verification.time_limit'"),
    "verification.time_limit = nan": (TOML + "[verification]\ntime_limit = nan\n", "'verification.time_limit'"),
    "verification.seed = -1": (TOML + "[verification]\nseed = -1\n", "'verification.seed'"),
    "evaluation.seed = 2**70": (TOML + f"[evaluation]\nseed = {2**70}\n", "'evaluation.seed'"),
    "a train option of the wrong type": (TOML + "[train_options]\nnum_envs = \"many\"\n", "num_envs"),
    "an unknown train option": (TOML + "[train_options]\nwarp = 9\n", "unknown trainer options"),
    "a missing property file": (TOML + "[verification]\nproperties = \"nope.json\"\n", "no such file"),
    "a date value": (TOML + "[train_options]\nseed_date = 1979-05-27\n", "must be a string, number or boolean"),
    "malformed TOML": ("name = [", "malformed TOML"),
    "a JSON config that is a list": (None, "must be a table"),
}
for _label, (_text, _part) in TOML_BAD.items():
    case(f"config: {_label}", "new", error=_part)(
        lambda fx, d, t=_text: ["experiment", str(write(d / "c.toml", t) if t is not None else
                                                  write(d / "c.json", "[1]")), "--out", str(d / "runs")])

INSTANCES_BAD = {
    "four fields": ("model.onnx,spec.vnnlib,5,extra\n", "expected onnx,vnnlib,timeout"),
    "a timeout of nan": ("model.onnx,spec.vnnlib,nan\n", "timeout must be positive"),
    "a missing model": ("missing.onnx,spec.vnnlib,5\n", "no such file"),
    "no instances": ("\n\n", "no instances"),
    "an unclosed quote": ('"model.onnx,spec.vnnlib,5\n', ""),
}
for _label, (_text, _part) in INSTANCES_BAD.items():
    case(f"instance list: {_label}", "new", error=_part)(
        lambda fx, d, t=_text: (shutil.copy(fx.model, d), shutil.copy(fx.spec, d)) and [
            "vnncomp", "batch", str(write(d / "i.csv", t)), "--out", str(d / "r.csv")])
case("vnncomp batch --reference that is a named pipe", "new", cheap=False, error="not a regular file")(
    lambda fx, d: (shutil.copy(fx.model, d), shutil.copy(fx.spec, d)) and [
        "vnncomp", "batch", str(write(d / "i.csv", "model.onnx,spec.vnnlib,5\n")), "--reference",
        str(fifo(d / "ref.csv")), "--out", str(d / "r.csv")])
case("vnncomp batch --out that is a named pipe", "new", cheap=False, error="not a regular file")(
    lambda fx, d: (shutil.copy(fx.model, d), shutil.copy(fx.spec, d)) and [
        "vnncomp", "batch", str(write(d / "i.csv", "model.onnx,spec.vnnlib,5\n")), "--out", str(fifo(d / "r.csv"))])
case("properties export --out onto a file", "new", error="o")(
    lambda fx, d: ["properties", "export", str(shutil.copy(fx.props, d)), "--format", "csv", "--out",
                   str(write(d / "o", "a file"))])


# --- running ----------------------------------------------------------------------------------------------------


def _limits() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP, MEMORY_CAP))
    os.nice(10)


def run_command(args: list[str], cwd: Path, timeout: float | None = None) -> Result:
    """``crop-verify ARGS`` in ``cwd`` under the time (default ``TIME_CAP``) and memory caps."""
    timeout = timeout or TIME_CAP
    start = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "crop_verify", *args], cwd=cwd, env=_env(), stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=_limits,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
        rc: int | None = proc.returncode
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        rc = None
    return Result(rc, out.decode("utf-8", "replace"), err.decode("utf-8", "replace"), time.monotonic() - start)


def snapshot(folder: Path) -> dict[Path, tuple]:
    """Every regular file under ``folder``: its size and hash (size and mtime for a sparse giant)."""
    out = {}
    for path in folder.rglob("*"):
        if path.is_symlink() or not path.is_file():
            continue
        info = path.stat()
        if info.st_size > 64 * 2**20:
            out[path] = (info.st_size, info.st_mtime_ns)
        else:
            out[path] = (info.st_size, hashlib.sha256(path.read_bytes()).hexdigest())
    return out


def csv_rows(folder: Path) -> dict[Path, int]:
    return {p: len(p.read_bytes().splitlines()) for p in folder.rglob("*.csv") if p.is_file() and not p.is_symlink()
            and p.stat().st_size < 64 * 2**20}


@dataclass
class Verdict:
    """What one case did: the problems found (empty: it passed) and the tallies of the probe."""

    case: Case
    result: Result
    problems: list[str] = field(default_factory=list)
    traceback: bool = False
    hang: bool = False
    memory: bool = False
    rows_lost: int = 0


MEMORY_SIGNS = ("MemoryError", "Unable to allocate", "can't allocate memory", "bad_alloc", "std::bad_alloc")


def judge(case: Case, folder: Path, result: Result, before: dict, rows: dict[Path, int]) -> Verdict:
    """The verdict on a finished command: exit status, stderr, files kept, the case's own check."""
    v = Verdict(case, result)
    v.hang = result.rc is None
    v.traceback = "Traceback (most recent call last)" in result.stderr
    v.memory = any(sign in result.stderr for sign in MEMORY_SIGNS)
    after = {p: n for p, n in csv_rows(folder).items() if p in rows}
    v.rows_lost = sum(max(0, rows[p] - after.get(p, 0)) for p in rows)
    if v.hang:
        v.problems.append(f"no exit within {TIME_CAP:.0f} s")
    elif result.rc != case.exit:
        v.problems.append(f"exit status {result.rc}, expected {case.exit}")
    if v.traceback:
        v.problems.append("a traceback")
    if v.memory:
        v.problems.append("a memory error")
    if case.exit == 2 and not v.hang:
        lines = result.stderr.splitlines()
        if len(lines) != 1 or not lines[0].startswith("crop-verify: error: "):
            v.problems.append(f"{len(lines)} lines on stderr")
        elif case.error and not any(part in lines[0] for part in case.error.split(" | ")):
            v.problems.append(f"the error line lacks {case.error!r}")
        changed = sorted(str(p.relative_to(folder)) for p, state in before.items() if snapshot_one(p) != state)
        if changed:
            v.problems.append(f"changed {changed}")
    if v.rows_lost:
        v.problems.append(f"{v.rows_lost} rows lost")
    if case.check is not None and not v.hang and result.rc == case.exit:
        try:
            message = case.check(folder, result)
        except Exception as exc:  # a check that cannot read what the command left is a failed case
            message = f"check failed: {type(exc).__name__}: {exc}"
        if message:
            v.problems.append(message)
    return v


def snapshot_one(path: Path) -> tuple | None:
    if path.is_symlink() or not path.is_file():
        return None
    info = path.stat()
    if info.st_size > 64 * 2**20:
        return info.st_size, info.st_mtime_ns
    return info.st_size, hashlib.sha256(path.read_bytes()).hexdigest()


def probe(case: Case, fixtures: Fixtures, folder: Path) -> Verdict:
    """Make the case's files in ``folder``, run its command there, and judge it."""
    folder.mkdir(parents=True, exist_ok=True)
    args = case.make(fixtures, folder)
    before, rows = snapshot(folder), csv_rows(folder)
    return judge(case, folder, run_command(args, folder), before, rows)


def _configure(source: Path, time_cap: float) -> None:
    """The checkout the commands run and their time cap, for the whole probe."""
    global SOURCE, TIME_CAP
    SOURCE, TIME_CAP = source.resolve(), time_cap


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--group", action="append", help="only this class (repeatable)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--keep", type=Path, help="keep the case folders and fixtures here")
    parser.add_argument("--list", action="store_true", help="list the cases and exit")
    parser.add_argument("--verbose", action="store_true", help="print every case's last stderr line")
    parser.add_argument("--time-cap", type=float, default=TIME_CAP, help="seconds per command")
    parser.add_argument("--source", type=Path, default=REPO, help="the checkout whose crop_verify the commands run")
    args = parser.parse_args(argv)
    _configure(args.source, args.time_cap)
    cases = [c for c in CASES if not args.group or c.group in args.group]
    if args.list:
        for c in cases:
            print(f"{c.group:10} {c.name}")
        print(f"{len(cases)} cases: {dict(Counter(c.group for c in cases))}")
        return 0
    root = args.keep or Path(tempfile.mkdtemp(prefix="hostile-probe-"))
    fixtures = Fixtures(root / "fixtures")
    if any(not c.cheap for c in cases):
        fixtures.runs()
    start = time.monotonic()
    with ThreadPoolExecutor(args.jobs) as pool:
        verdicts = list(pool.map(lambda ic: probe(ic[1], fixtures, root / f"case{ic[0]:03d}"), enumerate(cases)))
    for v in verdicts:
        if args.verbose and not v.problems:
            print(f"ok   [{v.case.group}] {v.case.name}: {(v.result.stderr.strip().splitlines() or [''])[-1][:200]}")
        if v.problems:
            print(f"FAIL [{v.case.group}] {v.case.name}: {'; '.join(v.problems)}")
            tail = (v.result.stderr.strip().splitlines() or [""])[-1][:300]
            print(f"     stderr: {tail}")
    failed = sum(bool(v.problems) for v in verdicts)
    print(f"{len(verdicts)} inputs in {time.monotonic() - start:.0f} s: {len(verdicts) - failed} as expected, "
          f"{failed} not; tracebacks {sum(v.traceback for v in verdicts)}, hangs {sum(v.hang for v in verdicts)}, "
          f"memory errors {sum(v.memory for v in verdicts)}, rows lost {sum(v.rows_lost for v in verdicts)}")
    print("by class: " + ", ".join(f"{g} {n}" for g, n in Counter(v.case.group for v in verdicts).items()))
    if args.keep is None:
        shutil.rmtree(root, ignore_errors=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
