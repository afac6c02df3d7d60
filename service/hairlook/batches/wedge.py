"""Wedges: every combination of a few job settings, what ``hairlook wedge`` renders and ``POST /v1/batches``
queues (one job per combination).

* an axis (:class:`WedgeAxis`, ``--set PATH=V1,V2,...`` on the command line) names a dotted path into the job
  (``render.spp``, ``scene.grooms.0.source``, ``scene.lights.0.irradiance``); integers index lists and ``*``
  means every element; a path starting with ``material.`` applies to every groom (``scene.grooms.*.material.``).
  Values are JSON where they parse (``0.5``, ``true``, ``[1, 0.8, 0.6]``, ``null``), else strings; commas inside
  brackets or quotes do not split;
* the combinations are counted before any is built: more than ``max_wedge_combinations`` (HAIRLOOK_..., default
  10 000) is a WedgeError naming the count; then every combination is validated through the job schema (an
  error names the combination and the field), one at a time: :func:`iter_combinations` builds each job when it
  is asked for instead of holding all of them;
* a combination's label is ``spp=4 model=chiang`` (:func:`label_of`), its folder name ``spp-4_model-chiang``
  (:func:`slug_of`).
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from hairlook.config import settings
from hairlook.schema.job import MAX_ERRORS, JobError, parse_job_json, validate_job

MATERIAL_ALIAS = ("scene", "grooms", "*", "material")


class WedgeError(ValueError):
    """A --set argument or a combination is unusable."""


@dataclass
class WedgeAxis:
    path: str
    values: list[Any]


# ------------------------------------------------------------------------------------------------ parsing
def split_values(text: str) -> list[str]:
    """Split on commas that are not inside [], {}, () or quotes."""
    out, cur, depth, quote = [], [], 0, None
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "\"'":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur))
    return [s.strip() for s in out]


def parse_value(text: str) -> Any:
    """A --set value: JSON where it parses (strictly, as a job file: no NaN, no duplicate keys, bounded digits and
    nesting), else the string itself ('quoted' strings lose their quotes)."""
    try:
        json.loads(text, parse_constant=lambda c: c)   # only to tell JSON from a plain string
    except json.JSONDecodeError:
        if len(text) >= 2 and text[0] == text[-1] == "'":
            return text[1:-1]
        return text
    except (RecursionError, ValueError):
        pass                                         # JSON, but one the strict parser below refuses
    try:
        return parse_job_json(text, max_bytes=max(len(text), 1))
    except JobError as e:
        raise WedgeError(f"value {text[:60]!r}{'...' if len(text) > 60 else ''}: {e.errors[0]}") from None


def parse_set(arg: str) -> WedgeAxis:
    if "=" not in arg:
        raise WedgeError(f"--set {arg!r}: expected PATH=V1,V2,...")
    path, _, vals = arg.partition("=")
    path = path.strip()
    if not path or any(not p for p in path.split(".")):
        raise WedgeError(f"--set {arg!r}: empty path component")
    values = [parse_value(v) for v in split_values(vals)]
    if not values or any(v == "" for v in values):
        raise WedgeError(f"--set {arg!r}: empty value")
    return WedgeAxis(path, values)


def path_parts(path: str) -> list[str]:
    parts = path.split(".")
    if parts[0] == "material":
        parts = [*MATERIAL_ALIAS, *parts[1:]]
    return parts


def set_path(data: dict, path: str, value: Any) -> None:
    """Set ``value`` at the dotted ``path`` of the job dict (creating missing objects; '*' = every element)."""

    def rec(node: Any, parts: list[str], where: str) -> None:
        key, rest = parts[0], parts[1:]
        if isinstance(node, list):
            if key == "*":
                targets = range(len(node))
            elif re.fullmatch(r"\d+", key):
                if int(key) >= len(node):
                    raise WedgeError(f"{path}: {where} has {len(node)} element(s), no index {key}")
                targets = [int(key)]
            else:
                raise WedgeError(f"{path}: {where} is a list; use an index or '*', not {key!r}")
            for i in targets:
                if rest:
                    if not isinstance(node[i], dict | list):
                        raise WedgeError(f"{path}: {where}.{i} is not an object")
                    rec(node[i], rest, f"{where}.{i}")
                else:
                    node[i] = copy.deepcopy(value)
            return
        if not isinstance(node, dict):
            raise WedgeError(f"{path}: {where} is not an object")
        if not rest:
            node[key] = copy.deepcopy(value)
            return
        if key not in node or node[key] is None:
            if rest[0] == "*" or re.fullmatch(r"\d+", rest[0]):
                raise WedgeError(f"{path}: {where}.{key} is not in the job (a list to index must exist)")
            node[key] = {}
        rec(node[key], rest, f"{where}.{key}" if where else key)

    rec(data, path_parts(path), "")


def _short(path: str) -> str:
    return path.split(".")[-1]


def _fmt(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def label_of(settings: dict[str, Any], sep: str = " ") -> str:
    return sep.join(f"{_short(k)}={_fmt(v)}" for k, v in settings.items())


def slug_of(settings: dict[str, Any]) -> str:
    """The label as a folder name: 'spp-4_model-chiang' (at most 80 characters)."""
    s = "_".join(f"{_short(k)}-{_fmt(v)}" for k, v in settings.items())
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", s)[:80].strip("_")


def count_combinations(axes: list[WedgeAxis], limit: int | None = None) -> int:
    """The number of combinations; WedgeError when it is above ``limit`` (default the max_wedge_combinations
    setting), before any combination is built."""
    limit = settings().max_wedge_combinations if limit is None else limit
    count = math.prod(len(a.values) for a in axes)
    if count > limit:
        sizes = " x ".join(f"{len(a.values)} ({a.path})" for a in axes)
        raise WedgeError(f"the wedge has {count} combinations ({sizes}); at most {limit} allowed "
                         "(HAIRLOOK_MAX_WEDGE_COMBINATIONS)")
    return count


def iter_combinations(job_data: dict, axes: list[WedgeAxis], source: str | None = None,
                      validate: bool = True, limit: int | None = None) -> Iterator[tuple[dict, dict]]:
    """(settings, job dict) for every combination, built one at a time (counted first, see count_combinations);
    each validated through the schema when ``validate`` (JobError naming the combination otherwise)."""
    count_combinations(axes, limit)
    for combo in itertools.product(*[a.values for a in axes]):
        chosen = {a.path: v for a, v in zip(axes, combo, strict=True)}
        data = copy.deepcopy(job_data)
        for p, v in chosen.items():
            set_path(data, p, v)
        if validate:
            try:
                validate_job(data, source)
            except JobError as e:
                raise JobError([f"[wedge {label_of(chosen)}] {line}" for line in e.errors[:MAX_ERRORS]], source,
                               count=e.count) from None
        yield chosen, data


def combinations(job_data: dict, axes: list[WedgeAxis], source: str | None = None,
                 limit: int | None = None) -> list[tuple[dict, dict]]:
    """(settings, job dict) for every combination, each validated through the schema (JobError otherwise).
    Holds every job dict: run_wedge uses iter_combinations instead."""
    return list(iter_combinations(job_data, axes, source, limit=limit))


def validate_combinations(job_data: dict, axes: list[WedgeAxis], source: str | None = None,
                          limit: int | None = None) -> int:
    """Validate every combination without keeping them; returns their number."""
    n = 0
    for _ in iter_combinations(job_data, axes, source, limit=limit):
        n += 1
    return n
