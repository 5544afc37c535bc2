"""Sweep specifications: a base scenario, overrides for every point, and axes.

A spec is a YAML file::

    name: gains-vs-delay                  # default: the file's stem
    base: thesis4-cdob                    # a scenario name, or a YAML path relative to the spec
    set: {duration_s: 5.0}                # overrides applied to every point
    grid:                                 # the Cartesian product of these axes, in this order
      controller.kp: [400, 900, 1600]     # one key: a list of values ...
      controller.kv: {start: 40, stop: 80, num: 3}      # ... or a range (num or step)
      delay:                              # a named axis: labelled sets of overrides
        const-0.1: {link.round_trip: {kind: constant, delay_s: 0.1}}
        sine:      {link.round_trip: {kind: sine, offset_s: 0.2, amplitude_s: 0.05}}
    points:                               # a list of points (times the grid)
      - {controller.kind: cdob}
      - {controller.kind: smith, controller.smith_delay_s: 0.2}
    random:                               # seeded random samples (times the grid and points)
      samples: 20
      seed: 1
      axes:
        controller.cdob_cutoff_rad_s: {log_uniform: [30, 300]}
        controller.kind: {choice: [cdob, cdob_tv]}
    plots:
      - {metric: tracking_rms_shifted_m, x: delay, y: controller.kp, kind: heatmap}
      - {metric: max_abs_x_m, x: controller.kp, kind: line, where: {delay: sine}}

A bilateral scenario (drives, operator, bilateral) is a base like any other: its keys are the
axes (``bilateral.kp``, ``operator.hand_stiffness_N_per_m``, ``drives.slave``, ...) and each point
resolves to a :class:`hil.bilateral.LoadedBilateral`; drive files named in a spec are relative
to the spec.

Every section is optional; the points are grid x points x random samples (each section that is
absent counts once). Values are YAML, written as the scenario would write them; relative
``file:`` paths are relative to the spec. Each axis value is checked against the config schema
when the spec is loaded (an unknown key or a bad value names the spec's line), every point is
resolved and checked before any runs (:mod:`hil.sweep.runner`).
"""
from __future__ import annotations

import copy
import json
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.config import ConfigError, RunConfig, build, load_config, parse_override
from hil.yamlsource import Origin, SourceError, SourceMap, load_yaml_file

TOP_KEYS = ("name", "description", "base", "set", "grid", "points", "random", "plots")
RANDOM_KEYS = ("samples", "seed", "axes")
PLOT_KEYS = ("metric", "x", "y", "kind", "aggregate", "log", "where")
PLOT_KINDS = ("heatmap", "line")
AGGREGATES = ("median", "mean", "max", "min")
DISTRIBUTIONS = ("uniform", "log_uniform", "int_uniform", "choice")
MAX_POINTS = 1_000_000


@dataclass(frozen=True)
class AxisValue:
    """One value of an axis: its label in the table and the overrides it applies."""

    label: Any
    overrides: tuple[tuple[str, Any], ...]
    origin: Origin


@dataclass(frozen=True)
class Axis:
    """A named axis: the table column ``name`` holds the label of the point's value."""

    name: str
    values: tuple[AxisValue, ...]
    origin: Origin


@dataclass(frozen=True)
class RandomAxis:
    """A key drawn from a distribution (``uniform``, ``log_uniform``, ``int_uniform``,
    ``choice``) for each random sample."""

    key: str
    dist: str
    args: tuple
    origin: Origin


@dataclass(frozen=True)
class PlotSpec:
    """A plot of ``metric`` over the axes ``x`` and ``y`` (``y`` may be empty for a line plot),
    over the points whose axes have the values in ``where`` (axis -> value)."""

    metric: str
    x: str
    y: str = ""
    kind: str = "heatmap"
    aggregate: str = "median"
    log: bool = True
    origin: Origin | None = None
    where: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class Point:
    """One point of the sweep: its index, its table labels, its overrides (``key=JSON`` text)
    and, for each override, the spec line that wrote it."""

    index: int
    labels: dict
    overrides: tuple[str, ...]
    origins: tuple[Origin, ...]


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep spec (see the module docstring)."""

    path: str
    name: str
    description: str
    base: str
    set_overrides: tuple[tuple[str, Any], ...]
    set_origin: Origin
    grid: tuple[Axis, ...]
    points: tuple[AxisValue, ...]
    point_columns: tuple[str, ...]
    random: tuple[RandomAxis, ...]
    random_samples: int
    random_seed: int
    plots: tuple[PlotSpec, ...]
    raw: dict = field(repr=False, default_factory=dict)

    @property
    def columns(self) -> tuple[str, ...]:
        """The axis columns of the results table, in order."""
        return (tuple(a.name for a in self.grid) + self.point_columns
                + tuple(r.key for r in self.random))

    @property
    def n_points(self) -> int:
        n = 1
        for axis in self.grid:
            n *= len(axis.values)
        return n * max(1, len(self.points)) * max(1, self.random_samples)

    def iter_points(self, start: int = 0, stop: int | None = None) -> Iterator[Point]:
        """The points ``start <= index < stop``, in a fixed order (the grid in axis order,
        the last axis fastest, then the points list, then the random samples)."""
        grid = [a.values for a in self.grid]
        points: list[AxisValue | None] = list(self.points) or [None]
        samples = self._samples() if self.random else [None]
        base = tuple(_override_text(k, v) for k, v in self.set_overrides)
        base_origins = (self.set_origin,) * len(base)
        radix = [len(g) for g in grid] + [len(points), len(samples)]
        stop = self.n_points if stop is None else min(stop, self.n_points)
        for index in range(max(0, start), stop):
            digits, rest = [], index
            for r in reversed(radix):
                rest, d = divmod(rest, r)
                digits.append(d)
            digits.reverse()
            combo = [g[d] for g, d in zip(grid, digits)]
            pv, sample = points[digits[-2]], samples[digits[-1]]
            labels, texts, origins = {}, list(base), list(base_origins)
            for axis, value in zip(self.grid, combo):
                labels[axis.name] = value.label
                for k, v in value.overrides:
                    texts.append(_override_text(k, v))
                    origins.append(value.origin)
            if pv is not None:
                given = dict(pv.overrides)
                for col in self.point_columns:
                    labels[col] = _label(given[col]) if col in given else None
                for k, v in pv.overrides:
                    texts.append(_override_text(k, v))
                    origins.append(pv.origin)
            if sample is not None:
                for ax, v in zip(self.random, sample):
                    labels[ax.key] = v
                    texts.append(_override_text(ax.key, v))
                    origins.append(ax.origin)
            yield Point(index, labels, tuple(texts), tuple(origins))

    def _samples(self) -> list[tuple]:
        import numpy as np

        rng = np.random.default_rng(self.random_seed)
        out = []
        for _ in range(self.random_samples):
            row = []
            for ax in self.random:
                if ax.dist == "uniform":
                    row.append(float(rng.uniform(*ax.args)))
                elif ax.dist == "log_uniform":
                    row.append(float(math.exp(rng.uniform(math.log(ax.args[0]),
                                                          math.log(ax.args[1])))))
                elif ax.dist == "int_uniform":
                    row.append(int(rng.integers(ax.args[0], ax.args[1] + 1)))
                else:
                    row.append(ax.args[int(rng.integers(0, len(ax.args)))])
            out.append(tuple(row))
        return out


def _label(value: Any) -> Any:
    """A table cell for an axis value: scalars as they are, structures as JSON text."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return json.dumps(value, sort_keys=True)


def _override_text(key: str, value: Any) -> str:
    """``key=value`` for :func:`hil.config.load_config`; JSON is YAML flow syntax."""
    return f"{key}={json.dumps(value, allow_nan=False)}"


def _plain(value: Any) -> Any:
    """SourceMaps and tuples to plain dicts and lists (for JSON and deep copies)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _resolve_files(value: Any, base: Path) -> Any:
    """``file:`` and ``eds:`` paths made absolute relative to the spec's folder."""
    if isinstance(value, dict):
        return {k: (str((base / v).resolve()) if k in ("file", "eds") and isinstance(v, str)
                    and v and not os.path.isabs(v) else _resolve_files(v, base))
                for k, v in value.items()}
    if isinstance(value, list):
        return [_resolve_files(v, base) for v in value]
    return value


def _resolve_drives(key: str, value: Any, base: Path) -> Any:
    """A bilateral point's drive files (``drives.master``, ``drives.slave``, ``drives:
    {master, slave}``) made absolute relative to the spec's folder."""
    def one(v: Any) -> Any:
        return str((base / v).resolve()) if isinstance(v, str) and v and \
            not os.path.isabs(v) else v

    if key in ("drives.master", "drives.slave"):
        return one(value)
    if key == "drives" and isinstance(value, dict):
        return {k: (one(v) if k in ("master", "slave") else v) for k, v in value.items()}
    return value


def _fail(msg: str, key: str, origin: Origin | None) -> None:
    raise ConfigError(msg, key, origin)


def _checked(value: Any, key: str, origin: Origin | None, folder: Path) -> Any:
    """A spec value as plain data (file paths resolved), refused when it cannot be written as
    JSON (NaN, infinity, dates, ...)."""
    value = _resolve_files(_plain(value), folder)
    try:
        json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as exc:
        _fail(f"value {value!r} cannot be used ({exc}); values are finite numbers, strings, "
              "booleans, null, lists and mappings", key, origin)
    return value


def _overrides_of(mapping: SourceMap, key: str, folder: Path) -> tuple[tuple[str, Any], ...]:
    if not isinstance(mapping, dict) or not mapping:
        _fail("must be a mapping of config keys to values", key, _origin(mapping, None))
    out = []
    for k, v in mapping.items():
        if not isinstance(k, str) or not k.strip(".") or " " in k:
            _fail(f"{k!r} is not a config key (key.path)", key, _origin(mapping, k))
        value = _checked(v, f"{key}.{k}", _origin(mapping, k), folder)
        out.append((k, _resolve_drives(k, value, folder)))
    return tuple(out)


def _origin(mapping: Any, key: Any) -> Origin | None:
    if isinstance(mapping, SourceMap):
        return mapping.origin_of(key) if key is not None else mapping.origin
    return None


def _is_range(value: Any) -> bool:
    return (isinstance(value, dict) and {"start", "stop"} <= set(value)
            and set(value) <= {"start", "stop", "num", "step"})


def _range_values(spec: dict, key: str, origin: Origin | None) -> list:
    start, stop = spec["start"], spec["stop"]
    for name in spec:
        if (isinstance(spec[name], bool) or not isinstance(spec[name], (int, float))
                or not math.isfinite(spec[name])):
            _fail(f"range {name} must be a finite number, got {spec[name]!r}", key, origin)
    if ("num" in spec) == ("step" in spec):
        _fail("a range needs exactly one of num or step", key, origin)
    if "num" in spec:
        num = spec["num"]
        if not isinstance(num, int) or not 1 <= num <= MAX_POINTS:
            _fail(f"range num must be a whole number in 1..{MAX_POINTS}, got {num!r}", key,
                  origin)
        if num == 1:
            return [start]
        vals = [start + (stop - start) * i / (num - 1) for i in range(num)]
    else:
        step = spec["step"]
        if step <= 0 or (stop - start) / step > MAX_POINTS:
            _fail(f"range step must be > 0 and give at most {MAX_POINTS} values", key, origin)
        n = int(math.floor((stop - start) / step + 1e-9)) + 1
        vals = [start + i * step for i in range(max(0, n))]
    if all(isinstance(v, int) for v in (start, stop, spec.get("step", 0))) and "step" in spec:
        return [int(v) for v in vals]
    return [round(float(v), 12) for v in vals]


def _parse_axis(name: str, value: Any, origin: Origin, folder: Path) -> Axis:
    if isinstance(value, list):
        if not value:
            _fail("an axis needs at least one value", f"grid.{name}", origin)
        value = [_resolve_drives(name, _checked(v, f"grid.{name}", origin, folder), folder)
                 for v in value]
        vals: Any = tuple(AxisValue(_label(v), ((name, v),), origin) for v in value)
        return Axis(name, vals, origin)
    if _is_range(value):
        vals = tuple(AxisValue(v, ((name, v),), origin)
                     for v in _range_values(value, f"grid.{name}", origin))
        if not vals:
            _fail("the range is empty", f"grid.{name}", origin)
        return Axis(name, vals, origin)
    if isinstance(value, dict) and value:
        vals = []
        for label, sets in value.items():
            vorigin = _origin(value, label) or origin
            vals.append(AxisValue(str(label), _overrides_of(sets, f"grid.{name}.{label}", folder),
                                  vorigin))
        return Axis(name, tuple(vals), origin)
    _fail("an axis is a list of values, a range {start, stop, num|step}, or a mapping of "
          "labels to overrides", f"grid.{name}", origin)
    raise AssertionError


def _parse_random(section: Any, origin: Origin, folder: Path) -> tuple:
    if not isinstance(section, dict):
        _fail("must be a mapping (samples, seed, axes)", "random", origin)
    for k in section:
        if k not in RANDOM_KEYS:
            _fail(f"unknown key (valid: {', '.join(RANDOM_KEYS)})", f"random.{k}",
                  _origin(section, k))
    samples = section.get("samples")
    if isinstance(samples, bool) or not isinstance(samples, int) or not 1 <= samples <= MAX_POINTS:
        _fail(f"must be a whole number in 1..{MAX_POINTS}", "random.samples",
              _origin(section, "samples") or origin)
    seed = section.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        _fail("must be a whole number >= 0", "random.seed", _origin(section, "seed") or origin)
    axes = section.get("axes")
    if not isinstance(axes, dict) or not axes:
        _fail("must map config keys to distributions", "random.axes",
              _origin(section, "axes") or origin)
    out = []
    for key, dist in axes.items():
        o = _origin(axes, key) or origin
        if not isinstance(dist, dict) or len(dist) != 1 or next(iter(dist)) not in DISTRIBUTIONS:
            _fail(f"must be one of {{{': [..]}, {'.join(DISTRIBUTIONS)}: [..]}}",
                  f"random.axes.{key}", o)
        kind, args = next(iter(dist.items()))
        if not isinstance(args, list) or not args:
            _fail(f"{kind} needs a list", f"random.axes.{key}", o)
        if kind != "choice":
            if len(args) != 2 or not all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                         for a in args) or args[0] > args[1]:
                _fail(f"{kind} needs [low, high] with low <= high", f"random.axes.{key}", o)
            if kind == "log_uniform" and args[0] <= 0:
                _fail("log_uniform needs low > 0", f"random.axes.{key}", o)
            if kind == "int_uniform" and not all(isinstance(a, int) for a in args):
                _fail("int_uniform needs whole numbers", f"random.axes.{key}", o)
        if kind != "choice" and not all(math.isfinite(a) for a in args):
            _fail(f"{kind} needs finite bounds", f"random.axes.{key}", o)
        out.append(RandomAxis(str(key), kind,
                              tuple(_checked(args, f"random.axes.{key}", o, folder)), o))
    return tuple(out), samples, seed


def _parse_plots(section: Any, origin: Origin) -> tuple[PlotSpec, ...]:
    if not isinstance(section, list):
        _fail("must be a list of {metric, x, y, kind}", "plots", origin)
    out = []
    for i, item in enumerate(section):
        key = f"plots[{i}]"
        o = _origin(item, None) or origin
        if not isinstance(item, dict):
            _fail("must be a mapping {metric, x, y, kind}", key, o)
        for k in item:
            if k not in PLOT_KEYS:
                _fail(f"unknown key (valid: {', '.join(PLOT_KEYS)})", f"{key}.{k}",
                      _origin(item, k) or o)
        for k in ("metric", "x"):
            if not isinstance(item.get(k), str) or not item.get(k):
                _fail("must be a non-empty string", f"{key}.{k}", _origin(item, k) or o)
        kind = item.get("kind", "heatmap")
        if kind not in PLOT_KINDS:
            _fail(f"must be one of {', '.join(PLOT_KINDS)}", f"{key}.kind", _origin(item, "kind") or o)
        agg = item.get("aggregate", "median")
        if agg not in AGGREGATES:
            _fail(f"must be one of {', '.join(AGGREGATES)}", f"{key}.aggregate",
                  _origin(item, "aggregate") or o)
        y = item.get("y", "")
        if not isinstance(y, str) or (kind == "heatmap" and not y):
            _fail("a heatmap needs y (an axis)", f"{key}.y", _origin(item, "y") or o)
        log = item.get("log", True)
        if not isinstance(log, bool):
            _fail("must be true or false", f"{key}.log", _origin(item, "log") or o)
        where = item.get("where", {})
        if not isinstance(where, dict):
            _fail("must map axes to values", f"{key}.where", _origin(item, "where") or o)
        out.append(PlotSpec(item["metric"], item["x"], y, kind, agg, log, o,
                            tuple((str(k), _label(_plain(v))) for k, v in where.items())))
    return tuple(out)


def load_spec(path: str | os.PathLike) -> SweepSpec:
    """Parse and check a sweep spec; raises :class:`ConfigError` naming the spec's file:line.

    The axis values are checked against the config schema here, each on the base scenario
    with the spec's ``set:`` (see :func:`check_axes`); combinations are checked per point.
    """
    path = Path(path)
    try:
        data = load_yaml_file(path)
    except SourceError as exc:
        raise ConfigError(getattr(exc, "message", str(exc)),
                          origin=getattr(exc, "origin", Origin(str(path)))) from None
    top = Origin(str(path), 1)
    if not isinstance(data, SourceMap):
        _fail("a sweep spec is a mapping (base, set, grid, points, random, plots)", "", top)
    for k in data:
        if k not in TOP_KEYS:
            import difflib

            near = difflib.get_close_matches(str(k), TOP_KEYS, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else ""
            _fail(f"unknown key{hint} (valid: {', '.join(TOP_KEYS)})", str(k), data.origin_of(k))
    folder = path.resolve().parent
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not name or "/" in name or name.startswith("."):
        _fail("must be a plain name (no '/')", "name", data.origin_of("name"))
    base = data.get("base")
    if not isinstance(base, str) or not base:
        _fail("a sweep needs base: a scenario name or a YAML path", "base",
              data.origin_of("base") if "base" in data else top)
    base_path = _resolve_base(base, folder, data.origin_of("base"))
    set_section = data.get("set", {})
    set_origin = data.origin_of("set") if "set" in data else top
    set_overrides = _overrides_of(set_section, "set", folder) if set_section else ()
    grid_section = data.get("grid", {})
    if not isinstance(grid_section, dict):
        _fail("must map axis names to values", "grid", data.origin_of("grid"))
    grid = tuple(_parse_axis(str(n), v, _origin(grid_section, n) or top, folder)
                 for n, v in grid_section.items())
    points: tuple[AxisValue, ...] = ()
    point_columns: tuple[str, ...] = ()
    if "points" in data:
        section = data["points"]
        if not isinstance(section, list) or not section:
            _fail("must be a non-empty list of mappings", "points", data.origin_of("points"))
        vals, cols = [], []
        for i, item in enumerate(section):
            o = _origin(item, None) or data.origin_of("points")
            ov = _overrides_of(item, f"points[{i}]", folder)
            vals.append(AxisValue(i, ov, o))
            cols += [k for k, _ in ov if k not in cols]
        points, point_columns = tuple(vals), tuple(cols)
    random: tuple[Any, ...] = ()
    samples, seed = 0, 0
    if "random" in data:
        random, samples, seed = _parse_random(data["random"], data.origin_of("random"), folder)
    names = [a.name for a in grid] + list(point_columns) + [r.key for r in random]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        _fail(f"axis {dup[0]!r} appears more than once (grid, points, random)", dup[0], top)
    plots = _parse_plots(data["plots"], data.origin_of("plots")) if "plots" in data else ()
    for p in plots:
        for k in (p.x, p.y) + tuple(w for w, _ in p.where):
            if k and k not in names:
                _fail(f"{k!r} is not an axis of this sweep (axes: {', '.join(names)})",
                      "plots", p.origin)
    spec = SweepSpec(str(path), name, str(data.get("description", "")), str(base_path),
                     set_overrides, set_origin, grid, points, point_columns, random, samples,
                     seed, plots, raw=_plain(data))
    if spec.n_points > MAX_POINTS:
        _fail(f"{spec.n_points} points; at most {MAX_POINTS}", "grid", top)
    if not names:
        _fail("a sweep needs grid, points or random", "", top)
    return spec


def _resolve_base(base: str, folder: Path, origin: Origin | None) -> Path:
    from hil.scenarios import scenario_dir

    p = Path(base)
    cand = p if p.is_absolute() else folder / p
    if cand.suffix in (".yaml", ".yml") or cand.exists():
        if not cand.is_file():
            _fail(f"file not found: {cand}", "base", origin)
        return cand.resolve()
    named = scenario_dir() / f"{base}.yaml"
    if named.is_file():
        return named.resolve()
    _fail(f"no scenario or file named {base!r} (see `hil scenarios`)", "base", origin)
    raise AssertionError


def is_bilateral_base(base: dict) -> bool:
    """Whether a base mapping (:func:`base_dict`) is a bilateral scenario's."""
    from hil.bilateral import is_bilateral

    return is_bilateral(base)


def base_dict(spec: SweepSpec, extra: tuple[str, ...] = ()) -> dict:
    """The base scenario resolved once (includes, defaults) with ``extra`` overrides, as a
    plain mapping that :func:`hil.config.load_config` (a bilateral base:
    :func:`hil.bilateral.load_bilateral_data`) takes again: each point resolves from it
    without reading YAML files."""
    from hil.bilateral import bilateral_data, load_bilateral_data, scenario_is_bilateral

    if scenario_is_bilateral(spec.base):
        data = bilateral_data(spec.base)
        for text in extra:
            parts, value = parse_override(text)
            _set(data, parts, value)
        drives = data.get("drives")
        if isinstance(drives, dict):  # --set drives.*: relative to the scenario, as hil run
            data["drives"] = _resolve_drives("drives", drives, Path(spec.base).parent)
        load_bilateral_data(copy.deepcopy(data), Path(spec.base).parent, (), spec.base)
        return data
    cfg = load_config(spec.base, list(extra))
    return _plain(cfg.to_dict())


def _set(data: dict, parts: list[str], value: Any) -> None:
    """``data[parts[0]]...[parts[-1]] = value`` on plain mappings (mappings made as needed)."""
    node = data
    for i, part in enumerate(parts[:-1]):
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        elif not isinstance(child, dict):
            raise ConfigError("is not a mapping, cannot set a key below it",
                              ".".join(parts[: i + 1]))
        node = child
    node[parts[-1]] = value


def resolve(base: dict, point: Point) -> Any:
    """The point's resolved config (a :class:`RunConfig`, or a
    :class:`hil.bilateral.LoadedBilateral` for a bilateral base); :class:`ConfigError`
    carries the spec line of the axis value that set the failing key (else of the point's
    first axis value)."""
    try:
        if is_bilateral_base(base):
            from hil.bilateral import load_bilateral_data

            return load_bilateral_data(copy.deepcopy(base), ".", list(point.overrides))
        return load_config(copy.deepcopy(base), list(point.overrides))
    except ConfigError as exc:
        raise ConfigError(exc.message, exc.key, blame(point, exc.key)) from None


def blame(point: Point, key: str) -> Origin | None:
    """The origin of the last override of ``point`` that touches ``key`` (same key, or one
    above or below it)."""
    found = None
    for text, origin in zip(point.overrides, point.origins):
        k = text.partition("=")[0]
        if key and (key == k or key.startswith(k + ".") or k.startswith(key + ".")):
            found = origin
    if found is not None:
        return found
    return point.origins[-1] if point.origins else None


def check_axes(spec: SweepSpec, extra: tuple[str, ...] = ()) -> dict:
    """Check every axis value on its own against the base (unknown keys, types, ranges);
    returns :func:`base_dict`. Raises :class:`ConfigError` naming the spec line."""
    try:
        base = base_dict(spec, extra)
    except ConfigError as exc:
        raise ConfigError(f"base scenario {spec.base}: {exc}", "base", None) from None
    set_texts = [_override_text(k, v) for k, v in spec.set_overrides]
    _check(base, set_texts, spec.set_origin)
    for axis in spec.grid:
        for value in axis.values:
            _check(base, set_texts + [_override_text(k, v) for k, v in value.overrides],
                   value.origin)
    for value in spec.points:
        _check(base, set_texts + [_override_text(k, v) for k, v in value.overrides], value.origin)
    for ax in spec.random:
        vals = ax.args if ax.dist == "choice" else ax.args[:2]
        for v in vals:
            _check(base, set_texts + [_override_text(ax.key, v)], ax.origin)
    return base


def _check(base: dict, texts: list[str], origin: Origin) -> None:
    """Types, ranges and unknown keys of ``texts`` on ``base`` (no cross-key checks: an axis
    value may need another axis's value to be valid; :func:`resolve` checks each point)."""
    data = copy.deepcopy(base)
    try:
        for text in texts:
            parts, value = parse_override(text)
            _set(data, parts, value)
        if is_bilateral_base(base):
            from hil.bilateral import BilateralConfig

            build(BilateralConfig, data)
        else:
            build(RunConfig, data)
    except ConfigError as exc:
        raise ConfigError(exc.message, exc.key, origin) from None
