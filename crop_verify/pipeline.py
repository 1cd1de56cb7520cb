"""One verification pipeline for every caller (``crop-verify verify``, the experiment runner, scripts):
load the ONNX policy, check its sizes against the property set, cross-check it with onnxruntime, sample, certify,
and build the results document, reporting partial documents as properties finish."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crop_verify.errors import InputError
from crop_verify.network import Network
from crop_verify.properties import PropertySet
from crop_verify.registry import Stop
from crop_verify.verify import Finished, Progress, VerificationResult, VerifyOptions, verify_properties

PARTIAL_EVERY = 2.0  # seconds between two partial results documents


@dataclass(frozen=True)
class Verified:
    """What a pipeline run produced: the network checked, the results document, and the per-property results."""

    net: Network
    document: dict[str, Any]
    results: list[VerificationResult]

    @property
    def interrupted(self) -> bool:
        return any(r.stop == Stop.INTERRUPT for r in self.results)


def check_sizes(net: Network, props: PropertySet, model: str | Path, props_name: str | Path) -> None:
    """Raise ``InputError`` unless the network's input and output sizes are those of the property set."""
    if net.input_size != props.input_size:
        raise InputError(f"{model} takes {net.input_size} inputs but {props_name} has input_size {props.input_size}")
    if net.output_size != props.num_actions:
        raise InputError(f"{model} gives {net.output_size} outputs but {props_name} has num_actions "
                         f"{props.num_actions}")


def verify_model(model: str | Path, props: PropertySet, props_name: str | Path, options: VerifyOptions,
                 samples: int = 10_000, seed: int = 0, check_points: int = 64, total_time: float | None = None,
                 progress: Progress | None = None, on_partial: Callable[[dict[str, Any]], None] | None = None,
                 on_result: Finished | None = None) -> Verified:
    """Verify every property of ``props`` on the ONNX policy ``model``; ``on_partial`` receives the results
    document of the properties finished so far each time one finishes (e.g. to write it, so a killed run keeps
    them), at most every ``PARTIAL_EVERY`` seconds and at most a tenth of the time: a set of thousands would
    otherwise rewrite a growing document thousands of times."""
    from crop_verify.estimate import estimate_properties
    from crop_verify.onnx_io import check_against_onnxruntime, load_onnx
    from crop_verify.results import results_document

    net = load_onnx(model)
    check_sizes(net, props, model, props_name)
    if len(props):
        check_against_onnxruntime(model, net, *props.boxes(), points=check_points, seed=seed)
    estimates = estimate_properties(net, props, samples=samples, seed=seed)
    done: dict[int, VerificationResult] = {}
    due = [time.monotonic() + PARTIAL_EVERY]

    def finished(i: int, result: VerificationResult) -> None:
        done[i] = result
        if on_result is not None:
            on_result(i, result)
        if on_partial is not None and time.monotonic() >= due[0]:
            start = time.monotonic()
            order = sorted(done)
            on_partial(results_document(model, props_name, props.with_properties(props.properties[k] for k in order),
                                        [done[k] for k in order], [estimates[k] for k in order], options.semantics))
            spent = time.monotonic() - start  # large sets: keep the rewriting under a tenth of the time
            due[0] = time.monotonic() + max(PARTIAL_EVERY, 9 * spent)

    results = verify_properties(net, props, options, progress, total_time, finished)
    return Verified(net, results_document(model, props_name, props, results, estimates, options.semantics), results)
