"""Loading, checking and selecting variants of cases.

``load_case("kundur-textbook", variant="st1a-pss")`` returns a validated :class:`Case`; any problem is a
:class:`~wadc.errors.CaseError` whose lines name the file, the component and the field.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections import Counter
from importlib import resources
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from wadc.case.schema import Case
from wadc.errors import CaseError

_BUNDLED_DIR = "data"


def bundled_cases() -> list[str]:
    """Names of the cases shipped with wadc."""
    root = resources.files("wadc.case") / _BUNDLED_DIR
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def _resolve(name_or_path: str | Path) -> tuple[str, str]:
    """Return (text, source label) for a bundled case name or a file path."""
    path = Path(name_or_path)
    if not str(name_or_path).strip():
        raise CaseError("''", [f"an empty case name; bundled cases: {', '.join(bundled_cases())}"])
    as_name = path.name == str(name_or_path)          # './kundur-textbook' is a path, never the bundled case
    bundled = as_name and (resources.files("wadc.case") / _BUNDLED_DIR / f"{name_or_path}.toml").is_file()
    if path.exists() and (path.suffix or not bundled):
        if path.is_dir():
            raise CaseError(str(path), ["is a folder, not a case file"])
        if path.suffix not in (".toml", ".json"):
            raise CaseError(str(path), [f"unknown case file type '{path.suffix}': use .toml or .json"])
        try:
            return path.read_text(encoding="utf-8-sig"), str(path)     # a byte-order mark is not TOML
        except UnicodeDecodeError as exc:
            raise CaseError(str(path), [f"not a UTF-8 text file ({exc.reason} at byte {exc.start})"]) from None
        except OSError as exc:
            raise CaseError(str(path), [f"cannot be read ({exc.strerror or exc})"]) from None
    name = str(name_or_path)
    root = resources.files("wadc.case") / _BUNDLED_DIR
    candidate = root / f"{name}.toml"
    if bundled:
        return candidate.read_text(encoding="utf-8"), f"{name} (bundled)"
    if path.suffix or not as_name:
        raise CaseError(str(name_or_path), ["file not found" + (
            "" if path.suffix else f" (a bundled case is named without a folder, e.g. {bundled_cases()[0]})")])
    raise CaseError(name, [f"no such file and no bundled case of that name; bundled cases: "
                           f"{', '.join(bundled_cases())}"])


class _DuplicateKey(ValueError):
    pass


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """JSON objects as TOML tables are: a key given twice is an error (json keeps the last, silently)."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _parse(text: str, source: str) -> dict[str, Any]:
    try:
        if source.endswith(".json"):
            return json.loads(text, object_pairs_hook=_no_duplicate_keys)
        return tomllib.loads(text)
    except _DuplicateKey as exc:
        raise CaseError(source, [f"not valid as a case: key '{exc}' is given twice in one object"]) from None
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise CaseError(source, [f"not valid {'JSON' if source.endswith('.json') else 'TOML'}: {exc}"]) from None


def _component_label(raw: dict[str, Any], loc: tuple) -> str:
    """'line #3 (5-6)' style label for a pydantic error location."""
    if not loc:
        return "case"
    section = loc[0]
    if len(loc) >= 2 and isinstance(loc[1], int) and isinstance(raw.get(section), list):
        k = loc[1]
        items = raw[section]
        item = items[k] if k < len(items) and isinstance(items[k], dict) else {}
        ident = item.get("id")
        if ident is None and "from" in item and "to" in item:
            ident = f"{item['from']}-{item['to']}"
        if ident is None and "bus" in item:
            ident = f"at bus {item['bus']}"
        label = f"{section} #{k + 1}" + (f" ({ident})" if ident is not None else "")
        rest = loc[2:]
    else:
        label = str(section)
        rest = loc[1:]
    if rest:
        label += f", field '{'.'.join(str(r) for r in rest)}'"
    return label


def _union_member(part) -> bool:
    """pydantic's tag for one alternative of a field that admits several types ('dict[str,any]',
    "literal['none']", 'int'), which it appends to the field's location."""
    return isinstance(part, str) and ("[" in part or part in ("int", "float", "str", "bool", "none"))


def _pydantic_problems(raw: dict[str, Any], exc: ValidationError) -> list[str]:
    """One line per field: the alternatives of a field that admits several types are merged into one."""
    by_loc: dict[tuple, list] = {}
    for err in exc.errors():
        loc = tuple(err["loc"])
        while loc and _union_member(loc[-1]):
            loc = loc[:-1]
        by_loc.setdefault(loc, []).append(err)
    problems = []
    for loc, errs in by_loc.items():
        msgs = []
        for err in errs:
            msg = err["msg"]
            if err["type"] == "extra_forbidden":
                msg = "unknown field"
            elif err["type"] == "missing":
                msg = "required field is missing"
            elif err["type"] == "value_error":       # the schema's own check: its message says what it got
                msg = msg.removeprefix("Value error, ")
            if msg not in msgs:
                msgs.append(msg)
        msg = "; or ".join(msgs)
        if errs[0]["type"] not in ("missing", "extra_forbidden", "value_error") and "input" in errs[0]:
            msg = f"{msg} (got {errs[0]['input']!r})"
        problems.append(f"{_component_label(raw, loc)}: {msg}")
    return problems


def check_topology(case: Case) -> list[str]:
    """Cross-reference checks the schema cannot do field by field."""
    problems: list[str] = []
    counts = Counter(b.id for b in case.bus)
    for bus_id, n in counts.items():
        if n > 1:
            problems.append(f"bus {bus_id}: duplicate bus id ({n} buses share it)")
    ids = set(counts)

    def ref(label: str, field: str, bus_id: int) -> None:
        if bus_id not in ids:
            problems.append(f"{label}, field '{field}': unknown bus {bus_id}")

    for k, ln in enumerate(case.line):
        label = f"line #{k + 1} ({ln.id or f'{ln.from_bus}-{ln.to_bus}'})"
        ref(label, "from", ln.from_bus)
        ref(label, "to", ln.to_bus)
        if ln.from_bus == ln.to_bus:
            problems.append(f"{label}: connects bus {ln.from_bus} to itself")
    for k, tr in enumerate(case.transformer):
        label = f"transformer #{k + 1} ({tr.id or f'{tr.from_bus}-{tr.to_bus}'})"
        ref(label, "from", tr.from_bus)
        ref(label, "to", tr.to_bus)
        if tr.from_bus == tr.to_bus:
            problems.append(f"{label}: connects bus {tr.from_bus} to itself")
    for k, sh in enumerate(case.shunt):
        ref(f"shunt #{k + 1}", "bus", sh.bus)
    for k, ld in enumerate(case.load):
        ref(f"load #{k + 1} ({ld.id or f'at bus {ld.bus}'})", "bus", ld.bus)

    # branch names as the simulator knows them (events and results address branches by these)
    branch_names = Counter([ln.id or f"line{k + 1}:{ln.from_bus}-{ln.to_bus}" for k, ln in enumerate(case.line)]
                           + [tr.id or f"xfmr{k + 1}:{tr.from_bus}-{tr.to_bus}"
                              for k, tr in enumerate(case.transformer)])
    for name, n in branch_names.items():
        if n > 1:
            problems.append(f"branch {name}: duplicate id ({n} lines/transformers share it; a trip or a "
                            f"flow would address only one of them)")
    for kind, items in (("shunt", case.shunt), ("load", case.load)):
        for ident, n in Counter(x.id for x in items if x.id is not None).items():
            if n > 1:
                problems.append(f"{kind} {ident}: duplicate {kind} id ({n} share it)")
    for kind, items in (("generator", case.generator), ("wind_farm", case.wind_farm), ("load", case.load),
                        ("shunt", case.shunt), ("line", case.line), ("transformer", case.transformer)):
        for k, x in enumerate(items):
            if x.id is not None and not x.id.strip():
                problems.append(f"{kind} #{k + 1}, field 'id': empty (give it a name, or leave it out where an id "
                                f"is optional)")
    machines = {g.id for g in case.generator} | {f.id for f in case.wind_farm}
    for ident in sorted({ld.id for ld in case.load if ld.id is not None} & machines):
        problems.append(f"load {ident}: id also used by a generator or wind farm (device names must be unique)")
    # a generator's controllers are devices '<id>.exc', '<id>.pss', '<id>.gov' (events and results name them so)
    controllers = {g.id + suffix for g in case.generator for suffix in (".exc", ".pss", ".gov")}
    for ident in sorted({ld.id for ld in case.load if ld.id is not None} & controllers):
        problems.append(f"load {ident}: id is the name of generator {ident.rsplit('.', 1)[0]}'s controller "
                        f"(device names must be unique)")
    gen_ids = Counter(g.id for g in case.generator)
    for gid, n in gen_ids.items():
        if n > 1:
            problems.append(f"generator {gid}: duplicate generator id")
    for g in case.generator:
        ref(f"generator {g.id}", "bus", g.bus)
        if g.q_min_mvar is not None and g.q_max_mvar is not None and g.q_min_mvar > g.q_max_mvar:
            problems.append(f"generator {g.id}, field 'q_min_mvar': {g.q_min_mvar} is above q_max_mvar "
                            f"{g.q_max_mvar}")
    farm_ids = Counter(f.id for f in case.wind_farm)
    for fid, n in farm_ids.items():
        if n > 1 or fid in gen_ids:
            problems.append(f"wind_farm {fid}: duplicate id")
    for f in case.wind_farm:
        ref(f"wind_farm {f.id}", "bus", f.bus)
    slacks = [g for g in case.generator if g.slack]
    if not slacks:
        problems.append("generator: no swing (slack) generator; set slack = true on one generator")
    elif len(slacks) > 1:
        problems.append(f"generator: more than one slack generator ({', '.join(g.id for g in slacks)})")

    problems += _scenario_times(case)
    problems += _scenario_targets(case, ids, set(branch_names))
    if problems:
        return problems

    # islands: every bus must reach the slack bus through in-service branches
    adj: dict[int, set[int]] = {b: set() for b in ids}
    for br in [*case.line, *case.transformer]:
        if br.in_service:
            adj[br.from_bus].add(br.to_bus)
            adj[br.to_bus].add(br.from_bus)
    start = slacks[0].bus
    seen = {start}
    stack = [start]
    while stack:
        for nb in adj[stack.pop()]:
            if nb not in seen:
                seen.add(nb)
                stack.append(nb)
    for b in case.bus:
        if b.id not in seen:
            problems.append(f"bus {b.id}: islanded (no in-service path to the slack bus {start})")
    return problems


def _event_times(ev) -> list[float]:
    times = [getattr(ev, k) for k in ("t", "t_on", "t_off", "t_reclose") if getattr(ev, k, None) is not None]
    if getattr(ev, "duration", None) is not None:
        times.append(ev.t + ev.duration)
    return times + list(getattr(ev, "times", []))


def _scenario_targets(case: Case, bus_ids: set[int], branch_names: set[str]) -> list[str]:
    """A scenario's faults and trips name buses and branches of the case (inputs and devices are checked
    against the device models when the system is built)."""
    problems = []
    for name, sc in case.scenarios.items():
        for k, ev in enumerate(sc.events):
            where = f"scenario '{name}', event #{k + 1} ({ev.type})"
            if ev.type == "bus_fault" and ev.bus not in bus_ids:
                problems.append(f"{where}, field 'bus': unknown bus {ev.bus}")
            if ev.type == "branch_trip" and ev.branch not in branch_names:
                problems.append(f"{where}, field 'branch': no branch named '{ev.branch}'; branches: "
                                f"{', '.join(sorted(branch_names))}")
    return problems


def _scenario_times(case: Case) -> list[str]:
    """An event of a scenario after the scenario's own t_end would never happen: an error in the file.
    (A shorter run chosen on the command line only warns: see ``Simulator.note_pending``.)"""
    problems = []
    for name, sc in case.scenarios.items():
        for k, ev in enumerate(sc.events):
            late = [t for t in _event_times(ev) if t > sc.t_end]
            if late:
                problems.append(f"scenario '{name}', event #{k + 1} ({ev.type}): at t = {max(late):g} s, after the "
                                f"scenario's t_end = {sc.t_end:g} s (it would never be applied)")
    return problems


VARIANT_FIELDS = ("exciter", "pss", "governor", "load_p_zip", "load_q_zip")


def _apply_variant(raw: dict[str, Any], variant_expr: str, source: str) -> dict[str, Any]:
    """The case with the variants of ``a+b`` applied. Each replaces whole devices (or load shares) on every
    generator (load); two that replace the same one are refused, as the result would depend on their order."""
    variants = raw.get("variants", {})
    raw = json.loads(json.dumps(raw))  # deep copy of plain data
    names = [name.strip() for name in variant_expr.split("+")]
    if any(not n for n in names):
        raise CaseError(source, [f"variant '{variant_expr}': an empty name; combine defined variants with '+', "
                                 f"e.g. st1a-pss+governors"])
    set_by: dict[str, str] = {}
    for name in names:
        if name not in variants:
            raise CaseError(source, [f"variant '{name}': not defined; defined variants: "
                                     f"{', '.join(sorted(variants)) or '(none)'}"])
        var = variants[name]
        for f in (f for f in VARIANT_FIELDS if var.get(f) is not None):
            if f in set_by:
                raise CaseError(source, [f"variants '{set_by[f]}' and '{name}' both set '{f}': combine only "
                                         f"variants that change different devices"])
            set_by[f] = name
        for device in ("exciter", "pss", "governor"):
            if device in var and var[device] is not None:
                for gen in raw.get("generator", []):
                    if var[device] == "none":
                        gen.pop(device, None)
                    else:
                        gen[device] = dict(var[device])
        for key, field in (("load_p_zip", "p_zip"), ("load_q_zip", "q_zip")):
            if var.get(key) is not None:
                for ld in raw.get("load", []):
                    ld[field] = dict(var[key])
    return raw


def case_label(source: str, variant: str | None, variants: dict | None = None) -> str:
    """How errors name a case: its file, and the variant applied, with what it replaces (``variants``: the
    case's definitions), so that a problem in a device the variant set points at the variant."""
    if not variant:
        return source
    sets = []
    for name in variant.split("+"):
        var = (variants or {}).get(name.strip())
        var = var.model_dump() if hasattr(var, "model_dump") else (var or {})
        fields = [f for f in VARIANT_FIELDS if var.get(f) is not None]
        if fields:
            sets.append(f"[variants.{name.strip()}] sets {', '.join(fields)}")
    return f"{source} with variant '{variant}' applied" + (f" ({'; '.join(sets)})" if sets else "")


def case_from_dict(raw: dict[str, Any], source: str = "<memory>", variant: str | None = None) -> Case:
    """Validate plain data (as read from TOML/JSON) into a :class:`Case`."""
    if not isinstance(raw, dict):
        raise CaseError(source, ["top level must be a table"])
    bad = _non_finite(raw)
    if bad:
        raise CaseError(source, [f"{p}: value is not a finite number" for p in bad])
    if variant is not None:        # '' too: an empty variant name is a mistake, not "no variant"
        try:                       # the file as written first: a malformed variant is named where it stands
            Case.model_validate(raw)
        except ValidationError as exc:
            raise CaseError(source, _pydantic_problems(raw, exc)) from None
        raw = _apply_variant(raw, variant, source)
    try:
        case = Case.model_validate(raw)
    except ValidationError as exc:
        raise CaseError(case_label(source, variant, raw.get("variants")), _pydantic_problems(raw, exc)) from None
    case.source = source
    case.variant = variant
    problems = check_topology(case)
    if problems:
        raise CaseError(case_label(source, variant, case.variants), problems)
    return case


def _non_finite(obj: Any, path: str = "") -> list[str]:
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _non_finite(v, f"{path}.{k}" if path else str(k))
    elif isinstance(obj, list):
        for k, v in enumerate(obj):
            ident = v.get("id", k + 1) if isinstance(v, dict) else k + 1
            out += _non_finite(v, f"{path} #{k + 1}" + (f" ({ident})" if ident != k + 1 else ""))
    elif isinstance(obj, float) and not math.isfinite(obj):
        out.append(path)
    return out


def load_case(name_or_path: str | Path, variant: str | None = None) -> Case:
    """Load a bundled case by name or a case file (.toml or .json), optionally with a variant."""
    text, source = _resolve(name_or_path)
    raw = _parse(text, source)
    return case_from_dict(raw, source, variant)
