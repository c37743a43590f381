"""The metric bands of ``workflow/expected.yaml``: each band parsed once into a :class:`Band`,
then judged in every variant it applies to.

A band names a metric (one value, or one per matching CSV row, of an artifact under
``results/<variant>/``) and what every value must meet: a band kind of :data:`BAND_KINDS`,
whose :class:`Operator` compares the value with a limit (a number, a ``@paper.`` value of
expected.yaml's ``paper`` section, or another metric times ``factor``). The artifact contract
is :mod:`mixedplatoon.report.checks`, which runs both and writes ``results/checks.json``.
"""

from __future__ import annotations

import dataclasses
import enum
import itertools
import json
import math
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import pandas as pd

METRIC = re.compile(r"^(?P<path>[^\[:]+)(\[(?P<filters>[^\]]*)\])?:(?P<field>.+)$")


class CheckError(ValueError):
    """A metric that cannot be read (missing file, key or row), or a malformed band."""


@dataclasses.dataclass(frozen=True)
class BandResult:
    """One band in one variant: ``value`` is the reported (worst) value, ``band`` the text."""

    name: str
    variant: str
    metric: str
    value: float | None
    band: str
    ok: bool
    severity: str


# --- reading metrics --------------------------------------------------------------------------

def _number(value: Any, where: str) -> float:
    """``value`` as a float, or a CheckError naming ``where``."""
    if isinstance(value, bool):
        raise CheckError(f"{where}: {value!r} is not a number")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise CheckError(f"{where}: {value!r} is not a number") from None


def resolve_metric(vdir: Path, metric: str) -> list[float]:
    """The value(s) a metric names in one variant's results (one per matching CSV row).

    Parameters
    ----------
    vdir : Path
        ``results/<variant>``.
    metric : str
        ``"<path>[col=value,...]:<column>"`` (CSV) or ``"<path>:<key>.<key>.<index>"`` (JSON).

    Returns
    -------
    list of float
        NaN for an empty CSV cell or a JSON ``NaN``; a non-numeric value raises CheckError.
    """
    match = METRIC.match(metric)
    if not match:
        raise CheckError(f"metric {metric!r}: expected '<path>[col=value,...]:<field>'")
    path = vdir / match["path"]
    if not path.is_file():
        raise CheckError(f"{path}: missing")
    field = match["field"]
    if path.suffix == ".json":
        try:
            node: Any = json.loads(path.read_text())
        except ValueError as err:
            raise CheckError(f"{path}: not valid JSON ({err})") from None
        for part in field.split("."):
            try:
                node = node[int(part)] if isinstance(node, list) else node[part]
            except (KeyError, IndexError, ValueError, TypeError):
                raise CheckError(f"{path}: no key {field!r}") from None
        return [_number(node, f"{path}: key {field!r}")]
    try:
        frame = pd.read_csv(path, dtype=str)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
        raise CheckError(f"{path}: not a readable CSV ({err})") from None
    for condition in filter(None, (match["filters"] or "").split(",")):
        column, _, value = condition.partition("=")
        if column not in frame.columns:
            raise CheckError(f"{path}: no column {column!r} (metric {metric!r})")
        frame = frame[frame[column] == value]
    if field not in frame.columns:
        raise CheckError(f"{path}: no column {field!r} (metric {metric!r})")
    if frame.empty:
        raise CheckError(f"{path}: no row matches {match['filters']!r}")
    return [math.nan if pd.isna(x) or x == "" else _number(x, f"{path}: column {field!r}")
            for x in frame[field]]


def paper_value(paper: Mapping[str, Any], reference: str) -> float:
    """``@paper.a.b.0`` -> the number at that path of the ``paper`` section."""
    node: Any = paper
    for part in reference.removeprefix("@paper.").split("."):
        try:
            node = node[int(part)] if isinstance(node, list) else node[part]
        except (KeyError, IndexError, ValueError, TypeError):
            raise CheckError(f"{reference}: no such value in expected.yaml's paper "
                             "section") from None
    return _number(node, reference)


def expand_band(band: Mapping[str, Any], config: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One band per combination of its ``for_each`` values, placeholders filled in; a
    combination with a value that ``except`` lists for its name (``{scenario: [a, b]}``) is
    left out (a scenario that another band covers instead)."""
    lists = {}
    for key, values in band.get("for_each", {}).items():
        if values == "@test_logs":
            values = list(config["dataset"]["test"])
        elif values == "@scenarios":
            values = list(config.get("scenarios", {}))
        elif values == "@model_scenarios":       # the HV is the model's own (no SUMO human)
            values = [name for name, entry in config.get("scenarios", {}).items()
                      if "human" not in entry]
        lists[key] = values
    left_out = {key: {str(v) for v in values} for key, values in band.get("except", {}).items()}
    expanded = []
    for combo in itertools.product(*lists.values()):
        fill = dict(zip(lists, (str(v) for v in combo)))
        if any(fill.get(key) in values for key, values in left_out.items()):
            continue
        expanded.append({key: value.format(**fill) if isinstance(value, str) else value
                         for key, value in band.items() if key not in ("for_each", "except")})
    return expanded



# --- operators and bands ----------------------------------------------------------------------

class Operator(enum.Enum):
    """How a band compares each value with its limit; the value is the operator's text."""

    AT_MOST = "<="
    AT_LEAST = ">="
    EQUALS = "=="
    WITHIN = "+-"

    def meets(self, value: float, limit: float, tol: float) -> bool:
        """Whether ``value`` meets the limit (``tol``: the half-width of ``WITHIN``)."""
        return COMPARISONS[self][0](value, limit, tol)

    def worst(self, values: list[float], limit: float) -> float:
        """Of finite ``values``, the one farthest toward a miss."""
        return COMPARISONS[self][1](values, limit)


#: Operator -> (whether a value meets the limit, the value farthest toward a miss).
COMPARISONS: dict[Operator, tuple[Callable[[float, float, float], bool],
                                  Callable[[list[float], float], float]]] = {
    Operator.AT_MOST: (lambda v, limit, tol: v <= limit, lambda vs, limit: max(vs)),
    Operator.AT_LEAST: (lambda v, limit, tol: v >= limit, lambda vs, limit: min(vs)),
    Operator.EQUALS: (lambda v, limit, tol: v == limit,
                      lambda vs, limit: max(vs, key=lambda v: abs(v - limit))),
    Operator.WITHIN: (lambda v, limit, tol: abs(v - limit) <= tol,
                      lambda vs, limit: max(vs, key=lambda v: abs(v - limit))),
}

#: Band kind -> its operator. ``target`` takes one of ``TOLERANCES``; the ``*_metric`` kinds
#: name another metric (times ``factor``).
KIND_OPERATORS = {"max": Operator.AT_MOST, "min": Operator.AT_LEAST, "eq": Operator.EQUALS,
                  "target": Operator.WITHIN, "max_metric": Operator.AT_MOST,
                  "min_metric": Operator.AT_LEAST}
BAND_KINDS = tuple(KIND_OPERATORS)
METRIC_KINDS = ("max_metric", "min_metric")
TOLERANCES = ("rel_tol", "abs_tol")
SEVERITIES = ("fail", "warn")


@dataclasses.dataclass(frozen=True)
class Band:
    """One expanded band of expected.yaml, its keys checked and its numbers read.

    Attributes
    ----------
    name, metric : str
        The band's name and the metric it judges.
    kind : str
        One of :data:`BAND_KINDS`.
    limit : float | str
        The number of ``max`` / ``min`` / ``eq`` / ``target``, a ``@paper.`` reference
        (``target``) or the other metric (``*_metric``); references are read when judged.
    written : str
        The limit as written in expected.yaml (the printed band quotes it).
    tolerance : tuple of (str, float) or None
        ``("rel_tol" | "abs_tol", value)`` of a target band.
    factor : float
        The factor on the other metric of a ``*_metric`` band (1 elsewhere).
    severity : str
        One of :data:`SEVERITIES`.
    """

    name: str
    metric: str
    kind: str
    limit: float | str
    written: str
    tolerance: tuple[str, float] | None
    factor: float
    severity: str

    @property
    def operator(self) -> Operator:
        return KIND_OPERATORS[self.kind]


def parse_band(spec: Mapping[str, Any]) -> Band:
    """One expanded band as a :class:`Band`, or a CheckError naming the band and the key.

    A band has exactly one kind of ``BAND_KINDS``; ``target`` exactly one of ``TOLERANCES``
    (and no other kind any); ``factor`` only with ``max_metric`` / ``min_metric`` (elsewhere it
    would be silently ignored); a severity of ``SEVERITIES`` (a typo must not turn a fail band
    into a warning); numbers where numbers are due.
    """
    name = spec.get("name", spec.get("metric"))
    kinds = [k for k in BAND_KINDS if k in spec]
    if len(kinds) != 1:
        raise CheckError(f"band {name!r}: needs exactly one of {', '.join(BAND_KINDS)}; "
                         f"has {kinds or 'none'}")
    (kind,) = kinds
    tolerances = [k for k in TOLERANCES if k in spec]
    if kind == "target" and len(tolerances) != 1:
        raise CheckError(f"band {name!r}: target needs exactly one of rel_tol, abs_tol; "
                         f"has {tolerances or 'none'}")
    if kind != "target" and tolerances:
        raise CheckError(f"band {name!r}: {tolerances[0]} applies only to a target band, "
                         f"not to {kind}")
    if "factor" in spec and kind not in METRIC_KINDS:
        raise CheckError(f"band {name!r}: factor applies only to max_metric / min_metric, "
                         f"not to {kind}")
    severity = spec.get("severity", "fail")
    if severity not in SEVERITIES:
        raise CheckError(f"band {name!r}: severity {severity!r}, expected one of "
                         f"{', '.join(SEVERITIES)}")
    written = str(spec[kind])
    is_reference = kind in METRIC_KINDS or (kind == "target" and written.startswith("@paper."))
    limit = written if is_reference else _number(spec[kind], f"band {name!r}: {kind}")
    tolerance = (tolerances[0], _number(spec[tolerances[0]], f"band {name!r}: {tolerances[0]}")
                 ) if tolerances else None
    return Band(name=name, metric=spec.get("metric", ""), kind=kind, limit=limit,
                written=written, tolerance=tolerance,
                factor=_number(spec.get("factor", 1.0), f"band {name!r}: factor"),
                severity=severity)


def band_variants(spec: Mapping[str, Any], config: Mapping[str, Any]):
    """(run variants the band applies to, names in its ``variants`` the config does not define).

    Without ``variants`` a band applies to every run variant; with it, to the run variants it
    names (a named variant that is defined but not run is skipped, one not defined is a typo).
    A single name given as a string is one variant, not its letters.
    """
    run_variants = list(config["run_variants"])
    if "variants" not in spec:
        return run_variants, []
    named = spec["variants"]
    named = [named] if isinstance(named, str) else list(named)
    defined = set(config.get("variants", {})) | set(run_variants)
    return [v for v in run_variants if v in named], [v for v in named if v not in defined]


@dataclasses.dataclass(frozen=True)
class Bound:
    """What a band asks of every value of its metric in one variant.

    Attributes
    ----------
    op : Operator
        The comparison.
    limit : float
        The number each value is compared with (a reference metric already times ``factor``).
    tol : float
        The half-width of ``Operator.WITHIN``; 0 otherwise.
    text : str
        The band as printed, e.g. ``">= 18 x <metric> = 0.00018"``.
    source : str
        What ``limit`` came from (the band's number, ``@paper...`` or the reference metric),
        named when it is NaN.
    """

    op: Operator
    limit: float
    tol: float
    text: str
    source: str


def band_bound(band: Band, vdir: Path, paper: Mapping[str, Any]) -> Bound:
    """The Bound of one band in one variant (reference metrics and paper values read here)."""
    op = band.operator
    if band.kind in METRIC_KINDS:
        others = resolve_metric(vdir, band.limit)
        if len(others) != 1:
            raise CheckError(f"band {band.name!r}: {band.kind} {band.limit!r} names "
                             f"{len(others)} values, expected one")
        limit = band.factor * others[0]
        return Bound(op, limit, 0.0, f"{op.value} {band.factor:g} x {band.limit} = {limit:.6g}",
                     band.limit)
    if band.kind != "target":
        return Bound(op, band.limit, 0.0, f"{op.value} {band.written}",
                     f"{band.kind} of band {band.name!r}")
    target = paper_value(paper, band.limit) if isinstance(band.limit, str) else band.limit
    key, tol = band.tolerance
    if key == "rel_tol":
        return Bound(op, target, tol * abs(target), f"{target} +- {100 * tol:g} %", band.written)
    return Bound(op, target, tol, f"{target} +- {tol:g}", band.written)


def meets(value: float, bound: Bound) -> bool:
    """Whether one value is in its band; a NaN or infinite value or limit never is."""
    if not (math.isfinite(value) and math.isfinite(bound.limit)):
        return False
    return bound.op.meets(value, bound.limit, bound.tol)


def worst_value(values: list[float], bound: Bound) -> float:
    """The value a band reports: the first non-finite one, else the farthest toward a miss."""
    for value in values:
        if not math.isfinite(value):
            return value
    return bound.op.worst(values, bound.limit)


def _non_finite_note(metric: str, values: list[float], bound: Bound) -> str:
    """``"; <what> is NaN"`` when a value or the limit is not finite, else ``""``."""
    if math.isnan(bound.limit):
        return f"; the limit ({bound.source}) is NaN"
    bad = [v for v in values if not math.isfinite(v)]
    if not bad:
        return ""
    what = "NaN" if math.isnan(bad[0]) else f"{bad[0]}, not finite"
    rows = f" in {len(bad)} of {len(values)} rows" if len(values) > 1 else ""
    return f"; {metric} is {what}{rows}"


def evaluate_band(band: Band, variant: str, results: Path,
                  paper: Mapping[str, Any]) -> BandResult:
    """One band judged in one variant's results.

    Parameters
    ----------
    band : Band
        One parsed band (:func:`parse_band`).
    variant : str
        The variant whose ``results/<variant>`` is read.
    results : Path
        The results directory.
    paper : Mapping
        The ``paper`` section of expected.yaml (for ``@paper.`` targets).

    Returns
    -------
    BandResult
        ``ok`` only when every value meets the band. A NaN value (or limit) is a miss whose band
        text names the metric and says it is NaN. An unreadable metric (or paper value) is a
        miss of the band's severity.
    """
    vdir = results / variant
    try:
        values = resolve_metric(vdir, band.metric)
        bound = band_bound(band, vdir, paper)
    except CheckError as err:
        return BandResult(band.name, variant, band.metric, None, f"unreadable: {err}", False,
                          band.severity)
    ok = all(meets(v, bound) for v in values)
    text = bound.text + _non_finite_note(band.metric, values, bound)
    return BandResult(band.name, variant, band.metric, worst_value(values, bound), text, ok,
                      band.severity)


def judge_spec(spec: Mapping[str, Any], variants: list[str], results: Path,
               paper: Mapping[str, Any]) -> list[BandResult]:
    """One expanded band, parsed once, judged in each of ``variants``; a malformed band is a
    miss of severity ``fail`` in each, naming the band and the key."""
    try:
        band = parse_band(spec)
    except CheckError as err:
        name = spec.get("name", spec.get("metric"))
        return [BandResult(name, v, spec.get("metric", ""), None, f"invalid band: {err}", False,
                           "fail") for v in variants]
    return [evaluate_band(band, v, results, paper) for v in variants]


def check_bands(results: Path, config: Mapping[str, Any],
                expected: Mapping[str, Any]) -> list[BandResult]:
    """Every band for every variant it names that runs; a named variant the config does not
    define is a miss of that band."""
    outcomes = []
    for raw in expected["bands"]:
        for spec in expand_band(raw, config):
            variants, undefined = band_variants(spec, config)
            for variant in undefined:
                outcomes.append(BandResult(
                    spec["name"], variant, spec.get("metric", ""), None,
                    f"invalid band: variants names {variant!r}, which the config does not "
                    f"define (defined: {sorted(config.get('variants', {}))})", False, "fail"))
            outcomes += judge_spec(spec, variants, results, expected["paper"])
    return outcomes


def band_status(outcome: BandResult) -> str:
    """``"ok"`` (met), ``"warn"`` (missed, severity warn) or ``"MISS"`` (missed, fail)."""
    if outcome.ok:
        return "ok"
    return "MISS" if outcome.severity == "fail" else "warn"


def format_outcome(outcome: BandResult) -> str:
    """One printed line: status, variant, band name, metric = value, band."""
    value = "n/a" if outcome.value is None else f"{outcome.value:.6g}"
    return (f"{band_status(outcome):<4}  [{outcome.variant}] {outcome.name}: {outcome.metric} = "
            f"{value}, band {outcome.band}")
