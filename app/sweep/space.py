"""The search space: configuration keys (the paths of ``--set``) and the values to try.

A space file::

    parameters:
      global_fusion.gating.chi2_confidence: [0.9, 0.95, 0.99]     # a list: grid / categorical
      global_fusion.huber_k: {low: 0.5, high: 3.0}                # a range: random / TPE
      global_fusion.gating.sigma_rms_threshold_m: {low: 1, high: 20, log: true}
      global_fusion.gating.chi2_window: {low: 1, high: 10, int: true}
      global_fusion.smoother_lag_s: {low: 5, high: 30, num: 6}    # a range with num: on a grid too
    objective: ape_global.rmse_m:mean          # optional (the command line wins)
    constraints: ["gnss_available_rate_pct:min >= 80"]

Every value a setting can take is checked against the configuration tree before any work
starts (an unknown key or a value out of range is refused with the key named).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from gvio.app.config import ConfigError, GvioConfig, read_yaml_mapping

AGGREGATES = ("mean", "median", "p90", "p95", "max", "min")


class SpaceError(ConfigError):
    """A search space that cannot be used; the message names the key."""


@dataclass(frozen=True)
class Choice:
    """A finite list of values (a grid axis, a categorical for random / TPE)."""

    values: tuple[Any, ...]

    def grid(self) -> tuple[Any, ...]:
        return self.values


@dataclass(frozen=True)
class Range:
    """A numeric interval [low, high], uniform or log-uniform, integer or real."""

    low: float
    high: float
    log: bool = False
    integer: bool = False
    num: int | None = None  # points on a grid

    def grid(self) -> tuple[Any, ...]:
        if self.num is None:
            raise SpaceError("a range needs num: N to be searched on a grid")
        if self.num == 1:
            return (self.low,)
        if self.log:
            a, b = math.log(self.low), math.log(self.high)
            pts = [math.exp(a + (b - a) * i / (self.num - 1)) for i in range(self.num)]
        else:
            pts = [self.low + (self.high - self.low) * i / (self.num - 1) for i in range(self.num)]
        return tuple(dict.fromkeys(round(p) for p in pts)) if self.integer else tuple(pts)


@dataclass(frozen=True)
class Objective:
    """An aggregate over the logs of one metrics.json figure (dotted path), minimised or maximised."""

    metric: str
    agg: str = "mean"
    maximize: bool = False

    @classmethod
    def parse(cls, text: str, maximize: bool = False) -> Objective:
        metric, _, agg = text.partition(":")
        agg = agg or "mean"
        if agg not in AGGREGATES:
            raise SpaceError(f"objective {text!r}: aggregate {agg!r} not one of {', '.join(AGGREGATES)}")
        return cls(metric.strip(), agg, maximize)

    def __str__(self) -> str:
        return f"{self.metric}:{self.agg}" + (" (maximised)" if self.maximize else "")


@dataclass(frozen=True)
class Constraint:
    """``metric:agg >= value`` (or ``<=``) over the logs; a setting breaking it cannot be best."""

    metric: str
    agg: str
    op: str
    value: float

    @classmethod
    def parse(cls, text: str) -> Constraint:
        m = re.fullmatch(r"\s*([\w.]+)(?::(\w+))?\s*(>=|<=)\s*([-+0-9.eE]+)\s*", text)
        if not m:
            raise SpaceError(f"constraint {text!r}: expected metric[:agg] >= value (or <=)")
        agg = m.group(2) or "mean"
        if agg not in AGGREGATES:
            raise SpaceError(f"constraint {text!r}: aggregate {agg!r} not one of {', '.join(AGGREGATES)}")
        return cls(m.group(1), agg, m.group(3), float(m.group(4)))

    def holds(self, x: float | None) -> bool:
        if x is None or not math.isfinite(x):
            return False
        return x >= self.value if self.op == ">=" else x <= self.value

    def __str__(self) -> str:
        return f"{self.metric}:{self.agg} {self.op} {self.value:g}"


@dataclass
class SearchSpace:
    parameters: dict[str, Choice | Range]
    objective: Objective | None = None
    constraints: list[Constraint] = field(default_factory=list)
    source_text: str = ""

    def grid(self) -> list[dict[str, Any]]:
        """Every combination (the Cartesian product of the axes), in file order."""
        keys = list(self.parameters)
        axes = []
        for k in keys:
            try:
                axes.append(self.parameters[k].grid())
            except SpaceError as e:
                raise SpaceError(f"{k}: {e}") from None
        return [dict(zip(keys, combo)) for combo in itertools.product(*axes)]


def load_space(path: str | Path) -> SearchSpace:
    """Reads and validates a space file (``SpaceError`` naming the file and key otherwise)."""
    p = Path(path)
    tree = read_yaml_mapping(p, what="search space")
    try:
        space = parse_space(tree)
    except SpaceError as e:
        raise SpaceError(f"{p}: {e}") from None
    space.source_text = p.read_text()
    return space


def parse_space(tree: dict) -> SearchSpace:
    unknown = set(tree) - {"parameters", "objective", "constraints"}
    if unknown:
        raise SpaceError(
            f"unknown section(s) {', '.join(sorted(unknown))}: expected parameters, objective, constraints"
        )
    params_tree = tree.get("parameters")
    if not isinstance(params_tree, dict) or not params_tree:
        raise SpaceError("'parameters' must be a non-empty mapping of configuration keys to values")
    params: dict[str, Choice | Range] = {}
    for key, spec in params_tree.items():
        params[str(key)] = _parse_parameter(str(key), spec)
    objective = Objective.parse(str(tree["objective"])) if tree.get("objective") else None
    cons = tree.get("constraints") or []
    if not isinstance(cons, list):
        raise SpaceError("'constraints' must be a list like ['gnss_available_rate_pct:min >= 80']")
    space = SearchSpace(params, objective, [Constraint.parse(str(c)) for c in cons])
    validate_space(space)
    return space


def _parse_parameter(key: str, spec: Any) -> Choice | Range:
    if isinstance(spec, list):
        if not spec:
            raise SpaceError(f"{key}: empty list of values")
        return Choice(tuple(tuple(v) if isinstance(v, list) else v for v in spec))
    if isinstance(spec, dict):
        extra = set(spec) - {"low", "high", "log", "int", "num"}
        if extra or "low" not in spec or "high" not in spec:
            raise SpaceError(f"{key}: a range is {{low: a, high: b[, log: true][, int: true][, num: N]}}, got {spec}")
        try:
            low, high = float(spec["low"]), float(spec["high"])
        except (TypeError, ValueError):
            raise SpaceError(f"{key}: low and high must be numbers, got {spec}") from None
        if not low < high:
            raise SpaceError(f"{key}: low {low:g} must be below high {high:g}")
        log_ = bool(spec.get("log", False))
        if log_ and low <= 0:
            raise SpaceError(f"{key}: a log range needs low > 0, got {low:g}")
        integer = bool(spec.get("int", False))
        num = spec.get("num")
        if num is not None and (not isinstance(num, int) or num < 1):
            raise SpaceError(f"{key}: num must be a positive integer, got {num!r}")
        if integer:
            low, high = int(math.ceil(low)), int(math.floor(high))
        return Range(low, high, log_, integer, num)
    return Choice((spec,))  # a single value: fixed for every setting


def validate_space(space: SearchSpace) -> None:
    """Builds the configuration tree with every value (ranges: both ends) of every key."""
    for key, spec in space.parameters.items():
        probes = spec.values if isinstance(spec, Choice) else (spec.low, spec.high)
        for v in probes:
            check_override(key, v)


def check_override(key: str, value: Any) -> None:
    """``SpaceError`` naming ``key`` when the tree with ``key = value`` is not a valid configuration."""
    tree: dict = {}
    node = tree
    parts = key.split(".")
    for k in parts[:-1]:
        node = node.setdefault(k, {})
    node[parts[-1]] = list(value) if isinstance(value, tuple) else value
    try:
        GvioConfig.model_validate(tree)
    except ValidationError as e:
        errs = e.errors()
        first = errs[0] if errs else {}
        loc = ".".join(str(x) for x in first.get("loc", ())) or key
        if first.get("type") == "extra_forbidden":
            raise SpaceError(f"{key}: unknown configuration key ({loc} does not exist)") from None
        raise SpaceError(f"{key}: value {value!r} refused: {first.get('msg', e)}") from None


def setting_id(overrides: dict[str, Any]) -> str:
    """A stable short id of a setting: the hash of its canonical JSON ("defaults" for none)."""
    if not overrides:
        return "defaults"
    text = json.dumps(canonical(overrides), sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def canonical(overrides: dict[str, Any]) -> dict[str, Any]:
    """JSON-ready overrides: tuples as lists, integral floats of integer keys left as they are."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in sorted(overrides.items())}


def overrides_to_set_args(overrides: dict[str, Any]) -> list[str]:
    """``["key=value", ...]`` for ``load_config`` / ``gvio run --set`` (values as JSON, which YAML reads)."""
    return [f"{k}={json.dumps(v)}" for k, v in canonical(overrides).items()]


def overrides_to_tree(overrides: dict[str, Any]) -> dict:
    """Nested mapping of the overrides: a YAML file for ``gvio run --config``."""
    tree: dict = {}
    for k, v in canonical(overrides).items():
        node = tree
        parts = k.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    return tree
