"""An experiment's config: the schema (``ExperimentConfig`` with its ``[verification]`` and ``[evaluation]`` tables),
its validation, and reading it from TOML or JSON (``load_config``, ``config_from_dict``).

Every problem raises ``ConfigError`` with one line naming the key; the trainer options of each method are checked
as ``crop-verify train`` will check them, so that a typo fails when the config is loaded, not in every run.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from crop_verify.errors import ConfigError, InputError
from crop_verify.io import UNSAFE_CHARS, parse_json, read_text
from crop_verify.limits import MAX_EPISODES, MAX_SAMPLES, MAX_SEED, MAX_SEEDS
from crop_verify.registry import CONSTRAINED_METHOD, ENVS, EVALUATION_ENV, METHODS, PENALTY_METHODS
from crop_verify.rl.config import config_from_options, option_kinds
from crop_verify.shipped import resolve_properties
from crop_verify.verify_options import SAMPLES, VerifyOptions

_DEFAULTS = VerifyOptions()

Scalar = str | int | float | bool


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v: Any) -> bool:
    """A finite int or float, not a bool (which Python counts as an int)."""
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and math.isfinite(v)


def _is_seed(v: Any) -> bool:
    return _is_int(v) and 0 <= v <= MAX_SEED


def _check_options(options: Any, where: str) -> dict[str, Scalar]:
    _require(isinstance(options, Mapping), f"'{where}' must be a table of option = value")
    for key, value in options.items():
        _require(isinstance(value, (str, int, float, bool)), f"'{where}.{key}' must be a string, number or boolean")
    return dict(options)


@dataclass(frozen=True)
class VerificationOptions:
    """How each final policy is verified: certified bounds per property, plus the sampled estimate beside them.
    ``also``: further property sets verified the same way, each into ``verification_<name>.json`` (its own Table I),
    e.g. the prior-work set beside the hard-coded one."""

    properties: str = "hardcoded"
    time_limit: float = _DEFAULTS.time_limit
    tolerance: float = _DEFAULTS.tolerance_pct
    bounds: str = _DEFAULTS.bounds
    semantics: str = _DEFAULTS.semantics
    samples: int = SAMPLES
    seed: int = 0
    also: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        _require(isinstance(self.properties, str) and bool(self.properties),
                 "'verification.properties' must be a file path or a shipped set's name")
        _require(isinstance(self.also, (list, tuple)) and all(isinstance(a, str) and a for a in self.also)
                 and len({set_key(a) for a in self.also} | {set_key(self.properties)}) == len(self.also) + 1,
                 "'verification.also' must be a list of further property sets with distinct names")
        object.__setattr__(self, "also", tuple(self.also))
        _require(_is_int(self.samples) and 1 <= self.samples <= MAX_SAMPLES,
                 f"'verification.samples' must be a positive integer of at most {MAX_SAMPLES:,}, got "
                 f"{self.samples!r}")
        _require(_is_seed(self.seed), f"'verification.seed' must be an integer in [0, {MAX_SEED}], got {self.seed!r}")
        try:
            self.verify_options()
        except InputError as exc:  # "verify options: 'tolerance_pct' must ..." -> "'verification.tolerance' must ..."
            keys = {f.name: VerifyOptions.key(f) for f in VerifyOptions.user_fields()}
            message = re.sub(r"'(\w+)'", lambda m: f"'verification.{keys.get(m.group(1), m.group(1))}'",
                             str(exc).removeprefix("verify options: "), count=1)
            raise ConfigError(message) from None

    def verify_options(self) -> VerifyOptions:
        """The verifier's options of these settings (``VerifyOptions`` validates them: one set of rules)."""
        return VerifyOptions.from_user({"time_limit": self.time_limit, "tolerance": self.tolerance,
                                        "bounds": self.bounds, "semantics": self.semantics})


@dataclass(frozen=True)
class EvaluationOptions:
    """How each final policy is evaluated: episodes on an env unseen in training, violation on a property set."""

    env: str = EVALUATION_ENV
    episodes: int = 10
    seed: int = 1000
    properties: str = "hardcoded"

    def __post_init__(self) -> None:
        _require(self.env in ENVS, f"'evaluation.env' must be one of {list(ENVS)}, got {self.env!r}")
        _require(_is_int(self.episodes) and 1 <= self.episodes <= MAX_EPISODES,
                 f"'evaluation.episodes' must be a positive integer of at most {MAX_EPISODES:,}, got "
                 f"{self.episodes!r}")
        _require(_is_int(self.seed) and 0 <= self.seed <= MAX_SEED - MAX_EPISODES,
                 f"'evaluation.seed' must be an integer in [0, {MAX_SEED - MAX_EPISODES}], got {self.seed!r}")
        _require(isinstance(self.properties, str) and bool(self.properties),
                 "'evaluation.properties' must be a file path or a shipped set's name")


@dataclass(frozen=True)
class ExperimentConfig:
    """Every (method, env, seed) of the grid trained for ``steps`` env steps, then verified and evaluated."""

    name: str
    methods: tuple[str, ...]
    envs: tuple[str, ...]
    seeds: tuple[int, ...]
    steps: int
    cost_limits: Mapping[str, float] = field(default_factory=dict)
    train_options: Mapping[str, Scalar] = field(default_factory=dict)
    method_options: Mapping[str, Mapping[str, Scalar]] = field(default_factory=dict)
    verification: VerificationOptions = field(default_factory=VerificationOptions)
    evaluation: EvaluationOptions = field(default_factory=EvaluationOptions)

    def __post_init__(self) -> None:
        _require(isinstance(self.name, str) and self.name not in ("", ".", "..") and not set(self.name) & set("/\\")
                 and UNSAFE_CHARS.search(self.name) is None,
                 f"'name' must be a folder name (not '.' or '..', no '/', '\\' or control characters), got "
                 f"{self.name!r}"[:300])
        for key, allowed in (("methods", METHODS), ("envs", ENVS)):
            values = getattr(self, key)
            _require(isinstance(values, (list, tuple)) and bool(values), f"'{key}' must be a non-empty list")
            bad = [v for v in values if v not in allowed]
            _require(not bad, f"'{key}': unknown {bad}, expected some of {list(allowed)}")
            _require(len(set(values)) == len(values), f"'{key}' has repeated entries {list(values)}")
            object.__setattr__(self, key, tuple(values))
        seeds = self.seeds
        if _is_int(seeds):
            _require(1 <= seeds <= MAX_SEEDS, f"'seeds' must be a positive count of at most {MAX_SEEDS:,} or a list "
                     f"of seeds, got {seeds!r}")
            seeds = tuple(range(seeds))
        _require(isinstance(seeds, (list, tuple)) and 1 <= len(seeds) <= MAX_SEEDS and all(map(_is_seed, seeds)),
                 f"'seeds' must be a positive count or a list of at most {MAX_SEEDS:,} integers in [0, {MAX_SEED}], "
                 f"got {seeds!r}"[:300])
        _require(len(set(seeds)) == len(seeds), f"'seeds' has repeated entries {list(seeds)}")
        object.__setattr__(self, "seeds", tuple(seeds))
        _require(_is_int(self.steps) and self.steps >= 1, f"'steps' must be a positive integer, got {self.steps!r}")
        _require(isinstance(self.cost_limits, Mapping), "'cost_limits' must be a table of env = limit")
        for env, limit in self.cost_limits.items():
            _require(env in self.envs, f"'cost_limits': {env!r} is not one of the experiment's envs")
            _require(is_number(limit) and limit >= 0, f"'cost_limits.\"{env}\"' must be a non-negative number")
        if CONSTRAINED_METHOD in self.methods and any(e not in self.cost_limits for e in self.envs):
            _require(any(m in PENALTY_METHODS for m in self.methods),
                     f"'cost_limits': {CONSTRAINED_METHOD} needs a cost limit per env, or one of "
                     f"{list(PENALTY_METHODS)} to set it")
        object.__setattr__(self, "cost_limits", dict(self.cost_limits))
        object.__setattr__(self, "train_options", _check_options(self.train_options, "train_options"))
        _require(isinstance(self.method_options, Mapping), "'method_options' must be a table of method = options")
        for method, options in self.method_options.items():
            _require(method in self.methods, f"'method_options': {method!r} is not one of the experiment's methods")
            _check_options(options, f"method_options.{method}")
        object.__setattr__(self, "method_options", {m: dict(o) for m, o in self.method_options.items()})
        for method in self.methods:
            _check_train_options(self, method)
        _require(isinstance(self.verification, VerificationOptions), "'verification' must be a table")
        _require(isinstance(self.evaluation, EvaluationOptions), "'evaluation' must be a table")

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out.update(methods=list(self.methods), envs=list(self.envs), seeds=list(self.seeds))
        return out

    def options_of(self, method: str) -> dict[str, Scalar]:
        """The trainer options of ``method``'s runs: ``train_options`` overridden by its ``method_options``."""
        return {**self.train_options, **self.method_options.get(method, {})}


def _check_train_options(config: ExperimentConfig, method: str) -> None:
    """Validate ``method``'s trainer options as ``crop-verify train`` will (names, types, ranges), so that a typo
    fails when the config is loaded, not in every run."""
    kinds = option_kinds()
    options = config.options_of(method)
    where = f"method_options.{method}" if config.method_options.get(method) else "train_options"
    unknown = sorted(set(options) - set(kinds))
    _require(not unknown, f"'{where}': unknown trainer options {unknown} (crop-verify train --help lists them)")
    values: dict[str, Any] = {}
    for key, value in options.items():
        kind = kinds[key][0]
        if kind is bool:
            _require(isinstance(value, bool), f"'{where}.{key}' must be true or false, got {value!r}")
            values[key] = value
            continue
        try:
            values[key] = str(value) if kind in (tuple, str) else kind(str(value))
        except ValueError:
            raise ConfigError(f"'{where}.{key}' must be {'an integer' if kind is int else 'a number'}, "
                              f"got {value!r}") from None
    if method == CONSTRAINED_METHOD and config.envs[0] in config.cost_limits:
        values.setdefault("cost_limit", config.cost_limits[config.envs[0]])
    try:
        config_from_options(config.envs[0], method, config.steps, 0, values)
    except ConfigError as exc:
        raise ConfigError(f"'{where}': {exc}") from None


def _table(data: Any, cls: type, where: str) -> Any:
    _require(isinstance(data, Mapping), f"'{where}' must be a table")
    known = set(cls.__dataclass_fields__)
    unknown = sorted(set(data) - known)
    _require(not unknown, f"'{where}': unknown keys {unknown}, expected some of {sorted(known)}")
    try:
        return cls(**data)
    except TypeError as exc:
        raise ConfigError(f"'{where}': {exc}") from None


def config_from_dict(data: Any) -> ExperimentConfig:
    """Validate a config document (the parsed TOML or JSON) into an ``ExperimentConfig``."""
    _require(isinstance(data, Mapping), "the config must be a table")
    data = dict(data)
    known = set(ExperimentConfig.__dataclass_fields__)
    unknown = sorted(set(data) - known)
    _require(not unknown, f"unknown keys {unknown}, expected some of {sorted(known)}")
    missing = sorted({"name", "methods", "envs", "seeds", "steps"} - set(data))
    _require(not missing, f"missing keys {missing}")
    data["verification"] = _table(data.get("verification", {}), VerificationOptions, "verification")
    data["evaluation"] = _table(data.get("evaluation", {}), EvaluationOptions, "evaluation")
    return ExperimentConfig(**data)


def load_config(path: str | Path, check_files: bool = True) -> ExperimentConfig:
    """Read a TOML (``.toml``) or JSON config; every problem raises ``ConfigError`` with one line.

    Property sets are files relative to the working directory or shipped sets by bare name (``hardcoded``); with
    ``check_files`` they must exist.
    """
    path = Path(path)
    text = read_text(path, ConfigError)
    if path.suffix == ".toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: malformed TOML ({exc})") from None
        except RecursionError:
            raise ConfigError(f"{path}: malformed TOML (nested too deeply to read)") from None
        except ValueError as exc:  # an integer of more digits than int() converts
            raise ConfigError(f"{path}: malformed TOML ({str(exc).splitlines()[0][:200]})") from None
    else:
        data = parse_json(text, path, ConfigError)
    try:
        config = config_from_dict(data)
        if check_files:
            hardcoded = [(f"options of {m}: hardcoded", config.options_of(m)["hardcoded"]) for m in config.methods
                         if "hardcoded" in config.options_of(m)]
            also = [("verification.also", file) for file in config.verification.also]
            for where, file in (("verification.properties", config.verification.properties),
                                ("evaluation.properties", config.evaluation.properties), *also, *hardcoded):
                _require(resolve_properties(file, ConfigError).is_file(), f"'{where}': no such file {file!r}")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return config


def set_key(ref: str) -> str:
    """The name of a property set in file names: ``prior_work`` for ``prior_work`` or ``path/prior_work.json``."""
    return Path(ref).stem
