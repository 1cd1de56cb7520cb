"""VNN-COMP instances: one (onnx, vnnlib, timeout) answered as ``sat``, ``unsat`` or ``timeout``, and batches.

``sat`` comes with a counterexample that onnxruntime has confirmed on the model as given (float32 input inside
the box, outputs in the unsafe region); ``unsat`` only when the certified violation is exactly 0 on every input
box. Counterexamples are searched first (``falsify``), so most failing instances end in milliseconds.
"""

from __future__ import annotations

import csv
import functools
import io
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from crop_verify.errors import InputError
from crop_verify.falsify import SearchOptions, find_counterexamples
from crop_verify.io import atomic_write_text
from crop_verify.network import Network
from crop_verify.onnx_io import load_onnx, onnx_runner
from crop_verify.properties import Property
from crop_verify.registry import DEFAULT_BOUNDS, DEFAULT_SEMANTICS, Status
from crop_verify.verify import BoxSearch, VerifyOptions
from crop_verify.vnnlib import VnnlibSpec, read_vnnlib

RESULTS = ("sat", "unsat", "timeout")
OVERHEAD = 0.5  # seconds of the timeout kept back for loading and writing


class InstanceError(InputError):
    """An instance list, reference file or instance that cannot be answered; one line naming the file."""


@dataclass(frozen=True)
class Answer:
    """The answer to one instance: ``result`` (one of ``RESULTS``), the time it took, how it was reached, and for
    ``sat`` the confirmed counterexample ``x`` with onnxruntime's outputs ``y``."""

    result: str
    seconds: float
    how: str
    x: np.ndarray | None = None
    y: np.ndarray | None = None

    def text(self) -> str:
        """The competition's result file: the answer word, then for ``sat`` ``((X_0 v) ... (Y_0 v) ...)``."""
        if self.result != "sat" or self.x is None or self.y is None:
            return self.result + "\n"
        pairs = [f"(X_{i} {float(v)!r})" for i, v in enumerate(self.x)]
        pairs += [f"(Y_{j} {float(v)!r})" for j, v in enumerate(self.y)]
        return "sat\n(" + "\n ".join(pairs) + ")\n"


def _float32_inside(x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray | None:
    """``x`` as float32 values that lie inside the box (moved inwards by one float32 step where rounding left it);
    None when the box holds no float32 point in some dimension."""
    lo32, hi32 = lower.astype(np.float32), upper.astype(np.float32)
    lo32 = np.where(lo32.astype(np.float64) < lower, np.nextafter(lo32, np.float32(np.inf)), lo32)
    hi32 = np.where(hi32.astype(np.float64) > upper, np.nextafter(hi32, np.float32(-np.inf)), hi32)
    if np.any(lo32 > hi32):
        return None
    return np.clip(x.astype(np.float32), lo32, hi32)


class _Confirmer:
    """Checks candidate counterexamples on the model with onnxruntime, as the competition does."""

    def __init__(self, onnx_path: Path) -> None:
        self.run = onnx_runner(onnx_path)

    def confirm(self, prop: Property, candidates: np.ndarray, num_outputs: int) -> tuple[np.ndarray, np.ndarray] | None:
        region = prop.region(num_outputs)
        lower, upper = np.array(prop.lower), np.array(prop.upper)
        points = [p for p in (_float32_inside(c, lower, upper) for c in candidates) if p is not None]
        if not points:
            return None
        x = np.stack(points)
        y = np.asarray(self.run(x.astype(np.float64)), dtype=np.float64).reshape(len(x), -1)
        unsafe = np.flatnonzero(region.holds(y))
        if unsafe.size == 0:
            return None
        return x[unsafe[0]].astype(np.float64), y[unsafe[0]]


CHECK_POINTS = 64
"""Points per input box at which the extracted network is checked against onnxruntime (as the verify pipeline)."""


def _check_values(net: Network, confirmer: _Confirmer, props: Sequence[Property], path: Path) -> None:
    """Refuse a model whose outputs are not the extracted network's, on ``CHECK_POINTS`` points of every input
    box (corners and centre among them): a dropped Softmax keeps the decision but not the values that VNN-LIB
    constraints compare, and an ``unsat`` is a proof about the extracted network."""
    rng = np.random.default_rng(0)
    for prop in props:
        lower, upper = np.array(prop.lower), np.array(prop.upper)
        corners = rng.integers(0, 2, (CHECK_POINTS // 2, len(lower))).astype(np.float64)
        unit = np.concatenate([[np.full(len(lower), 0.5)], corners, rng.random((CHECK_POINTS // 2 - 1, len(lower)))])
        x = (lower + (upper - lower) * unit).astype(np.float32).astype(np.float64)
        expected = net.forward(x)
        got = np.asarray(confirmer.run(x), dtype=np.float64).reshape(expected.shape)
        scale = max(1.0, float(np.abs(expected).max()))
        if float(np.abs(got - expected).max()) > 1e-4 * scale:
            raise InstanceError(f"{path}: the model's outputs are not its last affine layer's (a Softmax or similar "
                                f"tail?), and VNN-LIB constraints refer to the outputs' values")


QUICK_SEARCH = SearchOptions(samples=8192, steps=20, starts=64)
ATTACK = SearchOptions(samples=4096, steps=20, starts=1024, rounds=1000, seed=1)
"""The gradient attack between verification slices: many starts per clause, PGD rounds until its time is up."""
ATTACK_SECONDS = 1.0
"""The attack after the first verification slice of an input-split search: on ACAS Xu N1_9 property 7, whose
violating region input splitting does not reach in minutes, it finds a witness within 0.3 s for 8 seeds of 8 (a
round takes about 0.07 s); every proof that outlasts the slice pays it in full."""
FIRST_SLICE = 5.0  # seconds of verification before the first attack (most ACAS Xu proofs end within it)
RESERVE_SHARE, RESERVE_SECONDS = 0.2, 25.0  # of the timeout, at most, kept for the last attack
NEURON_SPLIT_DIMS = 12
"""Free input dimensions above which a ReLU network is searched by splitting neurons, not inputs."""


def solve(onnx_path: str | Path, vnnlib_path: str | Path, timeout: float,
          quick: SearchOptions = QUICK_SEARCH, attack: SearchOptions = ATTACK,
          bounds: str = DEFAULT_BOUNDS, semantics: str = DEFAULT_SEMANTICS) -> Answer:
    """Answer one instance within ``timeout`` seconds (wall time from the call): a quick counterexample search on
    every input box, then per box a short verification slice, a gradient attack, and verification with the rest of
    the time (input splitting in few dimensions, neuron splitting in many: ``decide_property``)."""
    start = time.perf_counter()
    onnx_path, vnnlib_path = Path(onnx_path), Path(vnnlib_path)
    net = load_onnx(onnx_path)
    spec: VnnlibSpec = read_vnnlib(vnnlib_path)
    if (spec.input_size, spec.output_size) != (net.input_size, net.output_size):
        raise InstanceError(f"{vnnlib_path}: declares {spec.input_size} inputs and {spec.output_size} outputs, "
                            f"{onnx_path} has {net.input_size} and {net.output_size}")
    confirmer = _Confirmer(onnx_path)
    _check_values(net, confirmer, spec.properties, onnx_path)

    def left() -> float:
        return timeout - (time.perf_counter() - start) - OVERHEAD

    def found(prop: Property, candidates: np.ndarray, how: str) -> Answer | None:
        witness = confirmer.confirm(prop, candidates, net.output_size) if len(candidates) else None
        return None if witness is None else Answer("sat", time.perf_counter() - start, how, *witness)

    from crop_verify import neuron_split

    float32 = semantics == "float32"
    for prop in spec.properties:
        answer = found(prop, find_counterexamples(net, prop, quick, float32=float32), "counterexample search")
        if answer is not None:
            return answer
    reserve = min(RESERVE_SHARE * timeout, RESERVE_SECONDS)
    searches: dict[str, Any] = {}
    for prop in spec.properties:
        outcome = "unknown"
        # a short verification slice and an attack (not after a neuron-split slice: that search proposes its own
        # candidates in every batch, and input splitting too, but ACAS Xu property 7 on N1_9 still needs the
        # attack); verification, going on from the slice's search, with the rest but a reserve, then a last attack
        for stage in (0, 1):
            seconds = min(FIRST_SLICE, left()) if stage == 0 else left() - reserve
            if seconds > 0:
                outcome, candidates = decide_property(net, prop, seconds, bounds, semantics, searches)
                if outcome == "unsat":
                    break
                how = "certified violating box" if outcome == "violated" else "branch-and-bound candidate"
                answer = found(prop, candidates, how)
                if answer is not None:
                    return answer
                if outcome == "violated":
                    return Answer("timeout", time.perf_counter() - start, "violating box, no float32 witness")
            relu = isinstance(searches.get(prop.name), neuron_split.GroupSearch)
            budget = (0.0 if relu else min(ATTACK_SECONDS, left())) if stage == 0 else left()
            if budget > 0:
                answer = found(prop, find_counterexamples(net, prop, attack, time_limit=budget, float32=float32),
                               "gradient attack")
                if answer is not None:
                    return answer
        if outcome != "unsat":
            search = searches.get(prop.name)
            status = f": {search.status()}" if isinstance(search, neuron_split.GroupSearch) else ""
            return Answer("timeout", time.perf_counter() - start, f"verification stopped{status}")
    return Answer("unsat", time.perf_counter() - start, "verified")


def decide_property(net: Network, prop: Property, seconds: float, bounds: str = DEFAULT_BOUNDS,
                    semantics: str = DEFAULT_SEMANTICS, searches: dict[str, Any] | None = None
                    ) -> tuple[str, np.ndarray]:
    """Whether ``prop``'s unsafe region is unreachable (``"unsat"``) within ``seconds``; else ``"violated"`` with
    the centres of boxes certified violating, or ``"unknown"`` with the search's candidate counterexamples
    (either to confirm as witnesses; empty if none). Input splitting where few inputs are free or the network
    is not piecewise linear; else alpha-CROWN at the root and neuron splitting. ``searches`` keeps the neuron-split
    search or the input-split one of each property between calls, so that a later call goes on from the open
    domains or boxes."""
    from crop_verify import neuron_split, primal
    from crop_verify.bounds import BoundNet, crown
    from crop_verify.bounds.linear import optimise
    from crop_verify.verify import Spec, _spec

    spec = _spec(net, prop, semantics)
    if not isinstance(spec, Spec):
        return ("unknown" if spec else "unsat"), (np.array([prop.lower]) if spec else np.zeros((0, net.input_size)))
    bnet = BoundNet.from_network(net, np.array(prop.lower), np.array(prop.upper), spec.matrix, spec.offset,
                                 semantics)
    if len(bnet.free) <= NEURON_SPLIT_DIMS or not bnet.piecewise_linear:
        boxes_search = None if searches is None else searches.get(prop.name)
        if boxes_search is None:
            options = VerifyOptions(bounds=bounds, tolerance_pct=0.0, witnesses=True, stop_at_violation=True,
                                    semantics=semantics)
            boxes_search = BoxSearch(bnet, spec.groups, spec.rows, options, prop.name)
            if searches is not None:
                searches[prop.name] = boxes_search
        result = boxes_search.run(seconds)
        boxes = result.violating_boxes
        if boxes is not None and len(boxes):
            return "violated", (boxes[:64, 0] + boxes[:64, 1]) / 2
        if result.candidates is not None:
            return "unknown", result.candidates
        return ("unsat" if result.upper_pct == 0.0 and result.status == Status.EXACT else "unknown"), boxes[:0, 0]
    import torch

    start = time.perf_counter()
    none = np.zeros((0, net.input_size))
    search = None if searches is None else searches.get(prop.name)
    if search is None:
        ones = torch.ones(1, bnet.input_size, dtype=torch.float64)
        with torch.inference_mode():
            root = crown(bnet, torch.zeros_like(ones), ones)
            if bool(neuron_split.assess(root, spec.groups, spec.rows)[0].all()):
                return "unsat", none
            found = primal.unsafe_points(bnet, primal.candidates(root, spec.groups, spec.rows),
                                               spec.groups, spec.rows)
            if len(found):
                return "unknown", bnet.to_input(found.numpy())
            root, warm = optimise(bnet, torch.zeros_like(ones), ones)
        lower, upper = np.array(prop.lower), np.array(prop.upper)
        search = neuron_split.GroupSearch.create(root, warm, spec.groups, spec.rows, lambda rows: BoundNet.from_network(
            net, lower, upper, spec.matrix[rows], spec.offset[rows], semantics))
        if searches is not None:
            searches[prop.name] = search
    left = seconds - (time.perf_counter() - start)
    if left <= 0:
        return "unknown", none
    result = search.run(left)
    if result.witnesses is not None:
        return "unknown", bnet.to_input(result.witnesses.numpy())
    return ("unsat" if result.proved else "unknown"), none


@dataclass(frozen=True)
class Instance:
    """One line of a competition instance list; paths resolved against the list's folder."""

    onnx: Path
    vnnlib: Path
    timeout: float

    @property
    def key(self) -> tuple[str, str]:
        return self.onnx.name, self.vnnlib.name


def read_instances(path: str | Path) -> list[Instance]:
    """Read ``onnx,vnnlib,timeout`` lines (no header), checking that every file exists and every timeout is > 0."""
    path = Path(path)
    try:
        lines = list(csv.reader(io.StringIO(path.read_text())))
    except (OSError, UnicodeDecodeError) as exc:
        raise InstanceError(f"{path}: cannot read ({exc.__class__.__name__})") from None
    out = []
    for number, row in enumerate(lines, start=1):
        if not row or not "".join(row).strip():
            continue
        if len(row) != 3:
            raise InstanceError(f"{path}:{number}: expected onnx,vnnlib,timeout, got {len(row)} fields")
        onnx_name, vnnlib_name, timeout = (v.strip() for v in row)
        try:
            seconds = float(timeout)
        except ValueError:
            raise InstanceError(f"{path}:{number}: timeout {timeout!r} is not a number") from None
        if not seconds > 0:
            raise InstanceError(f"{path}:{number}: timeout must be positive, got {timeout}")
        instance = Instance(path.parent / onnx_name, path.parent / vnnlib_name, seconds)
        for file in (instance.onnx, instance.vnnlib):
            if not file.is_file():
                raise InstanceError(f"{path}:{number}: no such file {file}")
        out.append(instance)
    if not out:
        raise InstanceError(f"{path}: no instances")
    return out


def read_reference(path: str | Path) -> dict[tuple[str, str], Mapping[str, str]]:
    """Published answers, keyed by (onnx file name, vnnlib file name): a CSV with ``onnx``, ``vnnlib`` and
    ``answer`` columns (other columns, e.g. other tools' times, are kept)."""
    path = Path(path)
    try:
        rows = list(csv.DictReader(io.StringIO(path.read_text())))
    except (OSError, UnicodeDecodeError) as exc:
        raise InstanceError(f"{path}: cannot read ({exc.__class__.__name__})") from None
    if not rows or not {"onnx", "vnnlib", "answer"} <= set(rows[0]):
        raise InstanceError(f"{path}: needs a header with onnx, vnnlib and answer columns")
    return {(Path(r["onnx"]).name, Path(r["vnnlib"]).name): r for r in rows}


RESULT_COLUMNS = ("onnx", "vnnlib", "timeout", "result", "seconds", "how", "reference", "wrong")


def _read_done(path: Path) -> dict[tuple[str, str], dict[str, str]]:
    if not path.exists():
        return {}
    try:
        rows = list(csv.DictReader(io.StringIO(path.read_text())))
    except (OSError, UnicodeDecodeError) as exc:
        raise InstanceError(f"{path}: cannot read ({exc.__class__.__name__})") from None
    if rows and tuple(rows[0]) != RESULT_COLUMNS:
        raise InstanceError(f"{path}: not a results file of vnncomp batch; move it away or pick another --out")
    return {(r["onnx"], r["vnnlib"]): r for r in rows}


def _write_rows(path: Path, rows: Iterable[Mapping[str, str]]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, RESULT_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, buffer.getvalue())


def _row(instance: Instance, answer: Answer, reference: Mapping[tuple[str, str], Mapping[str, str]]) -> dict:
    expected = reference.get(instance.key, {}).get("answer", "")
    wrong = bool(expected) and answer.result in ("sat", "unsat") and answer.result != expected
    return {"onnx": instance.onnx.name, "vnnlib": instance.vnnlib.name, "timeout": f"{instance.timeout:g}",
            "result": answer.result, "seconds": f"{answer.seconds:.3f}", "how": answer.how,
            "reference": expected, "wrong": "yes" if wrong else ""}


def _answer(instance: Instance, semantics: str = DEFAULT_SEMANTICS) -> tuple[Instance, Answer]:
    """One instance's answer; a bad instance (unreadable file, sizes that disagree) is a ``timeout`` with its error."""
    try:
        return instance, solve(instance.onnx, instance.vnnlib, instance.timeout, semantics=semantics)
    except InputError as exc:
        return instance, Answer("timeout", 0.0, f"error: {' '.join(str(exc).split())}"[:200])


def run_batch(instances: Sequence[Instance], out: str | Path,
              reference: Mapping[tuple[str, str], Mapping[str, str]] | None = None,
              on_result: Callable[[dict[str, str]], None] | None = None, backend: str = "local",
              address: str | None = None, jobs: int = 1, semantics: str = DEFAULT_SEMANTICS) -> list[dict[str, str]]:
    """Answer every instance, ``jobs`` at a time on ``backend`` (``crop_verify.backend``: local, or Ray at
    ``address``), writing ``out`` (CSV, in the list's order) atomically after each; instances already in ``out``
    are kept, not rerun, so a killed batch resumes where it stopped. ``on_result`` sees every row: those kept
    first, then each new one as it finishes."""
    from crop_verify.backend import map_jobs

    out, reference = Path(out), reference or {}
    done = _read_done(out)
    keys = {i.key for i in instances}
    others = [row for key, row in done.items() if key not in keys]
    todo = [i for i in instances if i.key not in done]
    if on_result is not None:
        for instance in instances:
            if instance.key in done:
                on_result(done[instance.key])
    for instance, answer in map_jobs(functools.partial(_answer, semantics=semantics), todo, backend, address, jobs):
        row = done[instance.key] = _row(instance, answer, reference)
        _write_rows(out, [*(done[i.key] for i in instances if i.key in done), *others])
        if on_result is not None:
            on_result(row)
    return [done[i.key] for i in instances]


def summary(rows: Sequence[Mapping[str, str]], reference: Mapping[tuple[str, str], Mapping[str, str]] | None = None
            ) -> str:
    """Solved, sat, unsat, timeout and wrong counts, total time, and the reference tools' total times."""
    count = {r: sum(row["result"] == r for row in rows) for r in RESULTS}
    wrong = sum(row["wrong"] == "yes" for row in rows)
    total = sum(float(row["seconds"]) for row in rows)
    lines = [f"instances {len(rows)}: solved {count['sat'] + count['unsat']} (sat {count['sat']}, unsat "
             f"{count['unsat']}), timeout {count['timeout']}, wrong {wrong}; total {total:.1f} s"]
    if reference:
        keys = {(row["onnx"], row["vnnlib"]) for row in rows}
        for column in [c for c in next(iter(reference.values())) if c.endswith("_s")]:
            times = [float(reference[k][column]) for k in keys if k in reference and reference[k].get(column)]
            if times:
                lines.append(f"reference {column[:-2]}: {sum(times):.1f} s on the same {len(times)} instances")
    return "\n".join(lines)
