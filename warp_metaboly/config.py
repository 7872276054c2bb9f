"""TOML run configurations → a validated :class:`RunConfig`.

Format (every table optional except that at least one cell must result)::

    description = "free text"        # optional
    device = "auto"                  # optional: "auto" (→ None), "cpu", "cuda", "cuda:N"

    [numerics]                       # keys of params.Numerics; the rest keep their defaults
    n_el = 16

    [defaults]                       # keys of params.Cell, applied to every cell
    mu_bar = 1e-5
    [defaults.activation]            # keys of params.Activation
    period = 15.0

    [[cell]]                         # one or more; keys of params.Cell plus "name", "replicates"
    name = "d=1.0"
    confinement = 1.0                # d_cap/d_cell; "none" or omitted: no wall
    [cell.activation]
    kind = "euglena"

    [[cell]]                         # a general wall r(z) instead of confinement / taper
    name = "profile"
    [cell.wall_profile]              # z, r in µm (lab frame, z = 0 the cell's start centre)
    z = [-200.0, 0.0, 200.0]         # or: file = "wall.npz" (.npz z, r; .npy (n, 2); .csv)
    r = [5.4, 4.5, 4.0]              # unit = "mm" for other length units

    [grid]                           # cartesian product over Cell keys (arrays of values)
    confinement = [0.875, 1.0, "none"]
    mu_bar = [1e-5, 1e-4]
    [grid.activation]
    period = [10.0, 15.0]

Precedence: params defaults < ``[defaults]`` < ``[[cell]]`` < ``[grid]``. The grid is a product
*with* the cells: every ``[[cell]]`` entry (or, with no ``[[cell]]``, one cell made of the
defaults) is expanded over all grid combinations; a key set both in a ``[[cell]]`` entry and
in ``[grid]`` is an error. Expansion order: cell entries in file order, then grid
combinations in ``itertools.product`` order (first grid key slowest), then replicates.
``replicates = n`` repeats an entry n times (labels get " #k").

Labels (``RunConfig.names``, one per cell, unique): the entry's ``name`` (default
``"cell<i>"`` for the i-th ``[[cell]]``, nothing for the defaults-only base), then
``key=value`` for each grid key, joined with ", "; e.g. ``"ref, confinement=0.875"``.

Quantities: any float field may be given with a unit, ``zeta = {value = 5e16, unit =
"N*s/m^5"}`` or ``zeta = "5e16 N*s/m^5"``, converted by :mod:`warp_metaboly.units` (the unit
must measure the field's quantity, :data:`FIELD_QUANTITIES`); bare numbers are kernel units
(µm, s, nN). ``"none"`` is None for the optional fields (``confinement``, ``motor_v_eps``).
Integers given for float fields become floats.

Every problem raises :class:`~warp_metaboly.params.ConfigError` naming the dotted path where
the offending value was written (``cell[2].activation.period``, ``grid.mu_bar[1]``,
``defaults.zeta``), the value and what is allowed, before any cell is built for compute;
a config with several problems raises :class:`ConfigErrors`, all of them listed. A file
that is missing, binary or not UTF-8 raises :class:`ConfigFileError` naming the file.

``RunConfig.raw`` is the validated configuration fully expanded: ``device``, optional
``description``, every ``numerics`` key, and one ``[[cell]]`` entry per cell with its label
and every Cell key (None as "none"). ``load_config(dump_toml(cfg.raw)) == cfg``.
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import hashlib
import importlib.resources
import itertools
import math
import os
import re
import tomllib
from dataclasses import dataclass, fields
from typing import Any, Mapping

from . import geometry
from .activation import check_compensable
from .errors import check_number
from .params import (Activation, Cell, ConfigError, Numerics, cell_from_dict,
                     numerics_from_dict, to_dict)
from .units import QUANTITIES, parse_quantity

__all__ = ["RunConfig", "load_config", "load_document", "config_from_dict", "demo_config",
           "dump_toml", "read_config_file", "ConfigErrors", "ConfigFileError",
           "FIELD_QUANTITIES", "TOP_LEVEL_KEYS", "cell_config", "field_units"]

TOP_LEVEL_KEYS = ("description", "device", "numerics", "defaults", "cell", "grid")
#: most problems one :class:`ConfigErrors` lists
MAX_REPORTED = 20
CELL_EXTRA_KEYS = ("name", "replicates")
MAX_REPLICATES = 1_000_000

#: (table, field) → quantity of :mod:`warp_metaboly.units` for every float field.
FIELD_QUANTITIES: dict[tuple[str, str], str] = {
    ("Cell", "Y"): "modulus_per_length",
    ("Cell", "D"): "energy",
    ("Cell", "K"): "volume_modulus",
    ("Cell", "k_contact"): "modulus_per_length",
    ("Cell", "delta"): "length",
    ("Cell", "mu_bar"): "inverse_velocity",
    ("Cell", "zeta"): "hydraulic_resistance",
    ("Cell", "tau_stall"): "modulus_per_length",
    ("Cell", "v_max"): "velocity",
    ("Cell", "strip_width"): "length",
    ("Cell", "motor_v_eps"): "velocity",
    ("Cell", "gauge_drag"): "drag_coefficient",
    ("Cell", "gauge_drag_free"): "drag_coefficient",
    ("Cell", "rest_shear"): "dimensionless",
    ("Cell", "taper"): "dimensionless",
    ("Cell", "rest_shear_envelope"): "dimensionless",
    ("Cell", "shape_exponent"): "dimensionless",
    ("Cell", "a"): "length",
    ("Cell", "b"): "length",
    ("Cell", "confinement"): "dimensionless",
    ("Activation", "shear"): "dimensionless",
    ("Activation", "period"): "time",
    ("Activation", "width"): "dimensionless",
    ("Activation", "wavelength"): "dimensionless",
    ("Activation", "phase"): "dimensionless",
    ("Numerics", "pole_grading"): "dimensionless",
    ("Numerics", "cycles"): "dimensionless",
    ("Numerics", "squeeze_cycles"): "dimensionless",
    ("Numerics", "ramp_cycles"): "dimensionless",
    ("Numerics", "xtol"): "length",
    ("Numerics", "translation_rtol"): "dimensionless",
    ("Numerics", "speed_rtol"): "dimensionless",
}


def field_units(table: str, key: str) -> str:
    """The unit a store writes for field ``key`` of ``table`` ("Cell", "Activation",
    "Numerics"): its quantity's kernel unit, "" for a field without one (ints, strings)."""
    q = FIELD_QUANTITIES.get((table, key))
    return QUANTITIES.get(q, "") if q else ""


def _field_kinds(cls) -> dict[str, tuple[str, bool]]:
    """name → (base type 'float'|'int'|'str'|'table', optional) from the annotations."""
    out = {}
    for f in fields(cls):
        t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        optional = "None" in t
        # "float | str": a number or a keyword (Numerics.cycles = "auto")
        base = t.replace("| None", "").replace("None |", "").replace("| str", "").strip()
        out[f.name] = (base if base in ("float", "int", "str", "bool") else "table", optional)
    return out


_KINDS = {cls.__name__: _field_kinds(cls) for cls in (Cell, Activation, Numerics)}
CELL_KEYS = tuple(_KINDS["Cell"])
ACTIVATION_KEYS = tuple(_KINDS["Activation"])
NUMERICS_KEYS = tuple(_KINDS["Numerics"])


@dataclass(frozen=True)
class RunConfig:
    """A validated run: shared numerics, one :class:`Cell` and one label per batch cell."""
    numerics: Numerics
    cells: list[Cell]
    names: list[str]
    device: str | None = None
    raw: dict = dataclasses.field(default_factory=dict, compare=True)

    @property
    def n_cells(self) -> int:
        return len(self.cells)


class ConfigErrors(ConfigError):
    """Several problems of one config, reported together (one line each); ``field``,
    ``value`` and ``allowed`` are the first's, ``errors`` all of them."""

    def __init__(self, errors: list[ConfigError]):
        self.errors = list(errors)
        first = self.errors[0]
        self.field, self.value, self.allowed = first.field, first.value, first.allowed
        ValueError.__init__(self, f"{len(self.errors)} problems:\n"
                            + "\n".join(f"  {e}" for e in self.errors))


class ConfigFileError(ConfigError):
    """A config file that cannot be read as UTF-8 TOML text: the message names the file
    and what is wrong with it (field ``"(file)"``, value the path)."""

    def __init__(self, path: str, problem: str):
        self.field, self.value, self.allowed = "(file)", path, problem
        ValueError.__init__(self, f"{path}: {problem}")


class ConfigFileNotFound(ConfigFileError, FileNotFoundError):
    """A config path that names no file (a :class:`FileNotFoundError` too)."""


def read_config_file(path: str | os.PathLike) -> str:
    """The text of a TOML config file; :class:`ConfigFileError` names the file and what is
    wrong: no such file (with the nearest name in its directory), a directory, unreadable,
    binary, or not UTF-8 (a Latin-1 file, say: its first bad byte and where it is)."""
    where = os.fspath(path)
    if not os.path.exists(where):
        hint = ""
        folder = os.path.dirname(where) or "."
        if os.path.isdir(folder):
            near = difflib.get_close_matches(os.path.basename(where),
                                             [f for f in os.listdir(folder)
                                              if f.endswith(".toml")], n=1)
            if near:
                hint = f"; did you mean {os.path.join(os.path.dirname(where), near[0])}?"
        else:
            hint = f" (no directory {folder})"
        raise ConfigFileNotFound(where, "no such file (the config argument is the path of a "
                                 "TOML file)" + hint)
    if os.path.isdir(where):
        raise ConfigFileError(where, "is a directory, not a TOML file")
    try:
        with open(where, "rb") as f:
            data = f.read()
    except OSError as e:
        raise ConfigFileError(where, f"cannot be read ({e.strerror or e})") from None
    if b"\x00" in data:
        raise ConfigFileError(where, "is a binary file, not TOML text")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise ConfigFileError(where, f"is not UTF-8 text (byte 0x{data[e.start]:02x} on line "
                              f"{line}); save it as UTF-8 (a TOML file is UTF-8)") from None


def parse_toml(text: str, where: str) -> dict:
    """A TOML document; invalid TOML raises :class:`ConfigError` (field ``"(toml)"``)."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("(toml)", where, f"invalid TOML: {e}") from None


# ---------------------------------------------------------------------------------------
# value conversion

def convert_field(cls_name: str, key: str, value: Any, path: str) -> Any:
    """One table value → its Python value in kernel units (no range checks here)."""
    base, optional = _KINDS[cls_name][key]
    if optional and isinstance(value, str) and value.strip().lower() == "none":
        return None
    if (cls_name, key) == ("Numerics", "cycles") and isinstance(value, str):
        if value.strip().lower() == "auto":
            return "auto"
        raise ConfigError(path, value, 'must be a number > 0 and <= 10000, or "auto" (until '
                          'the displacement per cycle settles, at most numerics.max_cycles)')
    if base == "float":
        quantity = FIELD_QUANTITIES.get((cls_name, key))
        if quantity is None and not isinstance(value, (int, float)):
            # a float field params gained without a documented quantity: numbers only
            raise ConfigError(path, value, "must be a number (kernel units); no unit is "
                              "documented for this field in config.FIELD_QUANTITIES")
        return parse_quantity(value, quantity, field=path)
    return value    # ints, strings: type and range checked by params (with the allowed set)


def _require_table(value: Any, path: str) -> Mapping:
    if not isinstance(value, Mapping):
        raise ConfigError(path, value, "must be a table")
    return value


def _unknown(path: str, tbl: Mapping, allowed) -> None:
    errors = [ConfigError(f"{path}.{key}" if path else str(key), tbl[key],
                          f"unknown key; allowed keys: {', '.join(allowed)}")
              for key in tbl if key not in allowed]
    if errors:
        raise errors[0] if len(errors) == 1 else ConfigErrors(errors)


def _convert_flat(cls_name: str, tbl: Mapping, path: str) -> dict:
    keys = tuple(_KINDS[cls_name])
    _unknown(path, tbl, keys)
    return {k: convert_field(cls_name, k, v, f"{path}.{k}") for k, v in tbl.items()}


def _convert_cell_table(tbl: Any, path: str, extra: bool) -> tuple[dict, dict, dict]:
    """A [defaults] or [[cell]] table → (values, provenance, extras).

    values: Cell keys (activation nested); provenance: "key" / "activation.key" → source
    path; extras: name / replicates."""
    tbl = _require_table(tbl, path)
    _unknown(path, tbl, CELL_KEYS + (CELL_EXTRA_KEYS if extra else ()))
    values, prov, extras = {}, {}, {}
    for key, value in tbl.items():
        p = f"{path}.{key}"
        if key == "activation":
            act = _convert_flat("Activation", _require_table(value, p), p)
            values["activation"] = act
            prov.update({f"activation.{k}": f"{p}.{k}" for k in act})
        elif key == "name":
            if not isinstance(value, str) or not value.strip():
                raise ConfigError(p, value, "must be a non-empty string")
            extras["name"] = value
        elif key == "replicates":
            if isinstance(value, bool) or not isinstance(value, int) \
                    or not 1 <= value <= MAX_REPLICATES:
                raise ConfigError(p, value, f"must be an integer in [1, {MAX_REPLICATES}]")
            extras["replicates"] = value
        else:
            values[key] = convert_field("Cell", key, value, p)
            prov[key] = p
    return values, prov, extras


def convert_grid(tbl: Any) -> list[tuple[str, list, list[str]]]:
    """[grid] → axes [(field key, values, source paths)] in file order."""
    tbl = _require_table(tbl, "grid")
    _unknown("grid", tbl, CELL_KEYS)
    items: list[tuple[str, str, str, Any]] = []   # (cls, key, dotted key, raw values)
    for key, value in tbl.items():
        if key == "activation":
            act = _require_table(value, "grid.activation")
            _unknown("grid.activation", act, ACTIVATION_KEYS)
            items += [("Activation", k, f"activation.{k}", v) for k, v in act.items()]
        else:
            items.append(("Cell", key, key, value))
    axes = []
    for cls_name, key, dotted, values in items:
        path = f"grid.{dotted}"
        if not isinstance(values, list) or not values:
            raise ConfigError(path, values, "must be a non-empty array of values")
        conv = [convert_field(cls_name, key, v, f"{path}[{j}]") for j, v in enumerate(values)]
        seen: dict = {}             # a set, not a scan of the values before: O(n) for long axes
        for j, v in enumerate(conv):
            h = _hashable(v)
            if h in seen:
                raise ConfigError(f"{path}[{j}]", values[j], "grid values must be distinct")
            seen[h] = j
        axes.append((dotted, conv, [f"{path}[{j}]" for j in range(len(values))]))
    return axes


def _hashable(v: Any) -> Any:
    """A key equal for equal grid values (a wall profile table is a dict)."""
    if isinstance(v, Mapping):
        return ("table", repr(sorted(v.items())))
    if isinstance(v, list):
        return ("list", repr(v))
    return v


#: the device names a config (and ``--device``) may give; "auto" is the default's choice
DEVICE_PATTERN = r"auto|cpu|cuda(:\d+)?"


def _parse_device(value: Any) -> str | None:
    if not isinstance(value, str) or not re.fullmatch(DEVICE_PATTERN, value):
        raise ConfigError("device", value, "must be 'auto', 'cpu', 'cuda' or 'cuda:N'")
    return None if value == "auto" else value


def _fmt(v: Any) -> str:
    if v is None:
        return "none"
    if isinstance(v, Mapping):          # a wall profile table: its file, or a digest
        if "file" in v:
            return f"profile:{os.path.basename(str(v['file']))}"
        return "profile:" + hashlib.sha256(repr(sorted(v.items())).encode()).hexdigest()[:8]
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


# ---------------------------------------------------------------------------------------

def config_from_dict(d: Mapping[str, Any]) -> RunConfig:
    """A validated :class:`RunConfig` from a parsed TOML document (see the module doc).

    Every problem is reported, not only the first: one error raises its
    :class:`ConfigError`, several a :class:`ConfigErrors` listing them (at most
    :data:`MAX_REPORTED`; the first of each entry and field)."""
    if not isinstance(d, Mapping):
        raise ConfigError("(config)", d, "must be a table")
    errors: list[ConfigError] = []
    failed = object()

    def attempt(fn, *args):
        try:
            return fn(*args)
        except ConfigErrors as e:
            errors.extend(e.errors)
        except ConfigError as e:
            errors.append(e)
        return failed

    attempt(_unknown, "", d, TOP_LEVEL_KEYS)
    description = d.get("description")
    if description is not None and not isinstance(description, str):
        errors.append(ConfigError("description", description, "must be a string"))
    device = attempt(_parse_device, d.get("device", "auto"))

    def _numerics():
        tbl = _convert_flat("Numerics", _require_table(d.get("numerics", {}), "numerics"),
                            "numerics")
        return numerics_from_dict(tbl, "numerics")
    numerics = attempt(_numerics)

    got = attempt(_convert_cell_table, d.get("defaults", {}), "defaults", False)
    defaults, def_prov = (({}, {}) if got is failed else got[:2])
    base_ok = got is not failed     # without valid numerics the cells are checked alone

    cell_list = d.get("cell", [])
    if isinstance(cell_list, Mapping):
        errors.append(ConfigError("cell", cell_list, "must be an array of tables: write "
                                  "[[cell]], not [cell]"))
        cell_list = []
    elif not isinstance(cell_list, list):
        errors.append(ConfigError("cell", cell_list, "must be an array of tables ([[cell]])"))
        cell_list = []
    entries = []
    for i, t in enumerate(cell_list):
        got = attempt(_convert_cell_table, t, f"cell[{i}]", True)
        if got is not failed:
            entries.append(got + (f"cell[{i}]",))

    axes = attempt(convert_grid, d["grid"]) if "grid" in d else []
    grid_ok = axes is not failed
    if not grid_ok:
        axes, base_ok = [], False
    if not cell_list and not axes and grid_ok:
        errors.append(ConfigError("cell", None, "at least one [[cell]] table or a [grid] is "
                                  "required"))
    if not cell_list:
        entries = [({}, {}, {}, "defaults")]

    cells: list[Cell] = []
    names: list[str] = []
    cell_dicts: list[dict] = []
    where: list[str] = []   # the entry each expanded cell came from, for duplicate names
    index: dict[str, int] = {}   # label → its cell, for duplicate labels in O(1)
    reported: set = set()        # (entry, field) already reported
    n_seen = 0                   # cells expanded so far, valid or not (the index in errors)
    combos = itertools.product(*[range(len(a[1])) for a in axes]) if base_ok else ()
    combos = list(combos)
    # each grid value's label part once, not once per combination
    parts_of = [[f"{key}={_fmt(v)}" for v in vals] for key, vals, _ in axes]
    for values, prov, extras, epath in entries if base_ok else ():
        if len(errors) >= MAX_REPORTED:
            break
        conflict = False
        for key, _, paths in axes:
            if key in prov:
                errors.append(ConfigError(prov[key], _lookup_dotted(values, key),
                                          f"also varied by grid.{key}; set it in one place "
                                          f"only"))
                conflict = True
        if conflict:
            continue
        head_parts = [extras["name"]] if "name" in extras else \
            ([f"cell{epath[5:-1]}"] if epath != "defaults" else [])
        for combo in combos:
            merged = {k: (dict(v) if k == "activation" else v) for k, v in defaults.items()}
            merged_prov = dict(def_prov)
            for k, v in values.items():
                if k == "activation":
                    merged.setdefault("activation", {}).update(v)
                else:
                    merged[k] = v
            merged_prov.update(prov)
            parts = list(head_parts)
            for a, ((key, vals, paths), j) in enumerate(zip(axes, combo)):
                if key.startswith("activation."):
                    merged.setdefault("activation", {})[key[11:]] = vals[j]
                else:
                    merged[key] = vals[j]
                merged_prov[key] = paths[j]
                parts.append(parts_of[a][j])
            label = ", ".join(parts)
            try:
                cell = cell_from_dict(merged, prefix="cell")
                if numerics is not failed:
                    _check_compensable(cell, numerics, "cell")
            except ConfigError as e:
                key = e.field[5:] if e.field.startswith("cell.") else e.field
                head = key.split(".", 1)[0]
                src = merged_prov.get(key)
                if src is None and head != key and head in merged_prov:
                    src = merged_prov[head] + key[len(head):]   # wall_profile.z[3]
                if src is None:
                    src = f"{epath}.{key}"
                allowed = e.allowed
                if axes or not src.startswith("cell["):
                    allowed += f" (in cell {n_seen}, {label!r})"
                n_seen += extras.get("replicates", 1)
                if (epath, src) not in reported:
                    reported.add((epath, src))
                    errors.append(ConfigError(src, e.value, allowed))
                if len(errors) >= MAX_REPORTED:
                    break
                continue
            n_rep = extras.get("replicates", 1)
            n_seen += n_rep
            as_dict = to_dict(cell)          # once per cell, shared by its replicates
            for r in range(n_rep):
                name = label if n_rep == 1 else f"{label} #{r}"
                if name in index:
                    if (epath, "name") not in reported:
                        reported.add((epath, "name"))
                        errors.append(ConfigError(
                            f"{epath}.name", extras.get("name", name),
                            f"cell labels must be unique; {name!r} is also the label of "
                            f"{where[index[name]]}"))
                    continue
                index[name] = len(names)
                cells.append(cell)
                names.append(name)
                cell_dicts.append(as_dict)
                where.append(epath)
    if errors:
        raise errors[0] if len(errors) == 1 else ConfigErrors(errors[:MAX_REPORTED])

    raw: dict[str, Any] = {}
    if description is not None:
        raw["description"] = description
    raw["device"] = device or "auto"
    raw["numerics"] = to_dict(numerics)
    raw["cell"] = [{"name": n, **c} for n, c in zip(names, cell_dicts)]
    return RunConfig(numerics=numerics, cells=cells, names=names, device=device, raw=raw)


def _check_compensable(cell: Cell, numerics: Numerics, prefix: str) -> None:
    """[D7] The check ``batch.make_batch`` makes before compute, made at load time too, so
    that a config whose pattern no offset β·e(σ) can keep volume-neutral is refused with
    its ConfigError by ``load_config`` (and ``warp-metaboly run`` exits 2 having written
    nothing) rather than when the batch is built. Evaluated on the run's quadrature; cached
    per (pattern, shape, resolution)."""
    a = cell.activation
    if a.kind == "none" or not a.compensate:
        return
    key = (cell.reference_shape, cell.rest_shear, cell.rest_shear_envelope, numerics.n_el,
           numerics.n_gauss, numerics.pole_grading)
    err = _compensable(a, *key)
    if err is None:
        return
    # the largest compensable shear of this pattern (bisection; only on the failing path)
    lo, hi = 0.0, float(a.shear)
    if _compensable(dataclasses.replace(a, shear=0.0), *key) is not None:
        allowed = "allowed: rest_shear > 0, or compensate = false, or kind = 'none'"
    else:
        for _ in range(14):
            mid = 0.5 * (lo + hi)
            if _compensable(dataclasses.replace(a, shear=mid), *key) is None:
                lo = mid
            else:
                hi = mid
        allowed = (f"must be >= 0 and <= {lo:.3g} at rest_shear = {cell.rest_shear:g} "
                   f"(or compensate = false)")
    raise ConfigError(f"{prefix}.activation.{err[0]}", err[1], f"{allowed}: {err[2]}")


@functools.lru_cache(maxsize=1024)
def _compensable(act: Activation, axes: tuple, rest_shear: float, envelope_p: float,
                 n_el: int, n_gauss: int, grading: float):
    ref = geometry.reference(n_el, n_gauss, grading, *axes)   # (a_Γ, b_Γ, n)
    try:
        check_compensable(act, ref.sigma, ref.volume_weight, rest_shear, prefix="",
                          envelope_p=envelope_p)
    except ConfigError as e:
        return e.field.lstrip("."), e.value, e.allowed
    return None


def _lookup_dotted(values: Mapping, key: str) -> Any:
    if key.startswith("activation."):
        return values.get("activation", {}).get(key[11:])
    return values.get(key)


def cell_config(attrs: Mapping, cell: int):
    """(Cell, Numerics) of cell ``cell`` of a store, from its root attrs (``attrs['config']``;
    the strings "none", "inf" and "nan" it records read back as None and floats)."""
    cfg = attrs["config"]
    raw = dict(cfg["cell"][cell])
    raw.pop("name", None)
    raw.pop("replicates", None)

    def clean(v):
        if isinstance(v, Mapping):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, str) and v.strip().lower() == "none":
            return None
        if isinstance(v, str) and v.strip().lower() in ("inf", "nan", "-inf"):
            return float(v)
        return v
    raw = clean(raw)
    num = cfg.get("numerics", {})
    numerics = numerics_from_dict(num) if num else Numerics()
    return cell_from_dict(raw), numerics


def load_config(source: str | bytes | os.PathLike) -> RunConfig:
    """Load a run config from a TOML file path or from TOML text.

    A ``PathLike`` is always a path; a ``str`` is a path if it names an existing file or
    ends in ``.toml`` without a newline, otherwise TOML text. Invalid TOML raises
    :class:`ConfigError` (field ``"(toml)"``)."""
    return config_from_dict(load_document(source))


def load_document(source: str | bytes | os.PathLike) -> dict:
    """The TOML document of a path or of TOML text, as :func:`load_config` reads it; a file
    that cannot be read raises :class:`ConfigFileError` (:func:`read_config_file`)."""
    if isinstance(source, bytes):
        try:
            text, where = source.decode("utf-8"), "<text>"
        except UnicodeDecodeError as e:
            raise ConfigFileError("<text>", f"is not UTF-8 ({e.reason} at byte "
                                  f"{e.start})") from None
    elif isinstance(source, os.PathLike) or (
            isinstance(source, str) and "\n" not in source
            and (source.endswith(".toml") or os.path.isfile(source))):
        where = os.fspath(source)
        text = read_config_file(where)
    elif isinstance(source, str):
        text, where = source, "<text>"
    else:
        raise TypeError(f"load_config needs a path or TOML text, not {type(source).__name__}")
    return parse_toml(text, where)


def differences(a: Any, b: Any, path: str = "", limit: int = 8) -> list[str]:
    """The dotted paths (``numerics.cycles``, ``cell[2].activation.period``) where two
    configurations (plain nested dicts and lists, e.g. ``RunConfig.raw`` and a store's
    recorded copy) differ, at most ``limit``."""
    out: list[str] = []

    def walk(x, y, p):
        if len(out) >= limit:
            return
        if isinstance(x, Mapping) and isinstance(y, Mapping):
            for k in list(x) + [k for k in y if k not in x]:
                walk(x.get(k, _MISSING), y.get(k, _MISSING), f"{p}.{k}" if p else str(k))
        elif isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
            for i, (u, v) in enumerate(zip(x, y)):
                walk(u, v, f"{p}[{i}]")
        elif isinstance(x, list) and isinstance(y, list):
            out.append(f"{p or '(config)'} ({len(x)} against {len(y)} entries)")
        elif x != y and not (isinstance(x, float) and isinstance(y, float)
                             and math.isnan(x) and math.isnan(y)):
            out.append(p or "(config)")
    walk(a, b, path)
    return out


_MISSING = object()


def demo_config(speed_rtol: float | None = None) -> RunConfig:
    """The packaged demo (``warp_metaboly/data/demo.toml``): the SI's confinements
    d_cap/d_cell = 0.875, 1.0, 1.375, 1.8 and one unconfined cell, default activation,
    n_el = 20, steps_per_cycle = 100, cycles = 3. With ``speed_rtol`` the same cells under
    BDF2 [D11], each at the resolution BDF2's measured table gives for that speed error
    (:mod:`warp_metaboly.accuracy`)."""
    text = (importlib.resources.files("warp_metaboly") / "data" / "demo.toml").read_text(
        encoding="utf-8")
    cfg = load_config(text)
    if speed_rtol is None:
        return cfg
    check_number("demo --speed-rtol", speed_rtol, 0.0, 0.5, lo_open=True)
    raw = copy.deepcopy(cfg.raw)
    raw["numerics"].update(speed_rtol=speed_rtol, time_scheme="bdf2")
    return load_config(dump_toml(raw))


# ---------------------------------------------------------------------------------------
# minimal TOML writer

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f",
            "\r": "\\r"}


def _toml_str(s: str) -> str:
    out = []
    for ch in s:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(k: Any) -> str:
    if not isinstance(k, str):
        raise TypeError(f"TOML keys must be strings, not {k!r}")
    return k if _BARE_KEY.fullmatch(k) else _toml_str(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    if v is None:
        raise TypeError("TOML has no null; write None as the string \"none\"")
    if hasattr(v, "item"):          # numpy scalar
        return _toml_value(v.item())
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, Mapping) for x in v)


def _emit(tbl: Mapping, path: list[str], lines: list[str], header: str | None) -> None:
    if header is not None:
        if lines:
            lines.append("")
        lines.append(header)
    subtables = []
    for k, v in tbl.items():
        if isinstance(v, Mapping) or _is_table_array(v):
            subtables.append((k, v))
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in subtables:
        dotted = ".".join(_toml_key(p) for p in path + [k])
        if isinstance(v, Mapping):
            _emit(v, path + [k], lines, f"[{dotted}]")
        else:
            for item in v:
                _emit(item, path + [k], lines, f"[[{dotted}]]")


def dump_toml(data: Mapping[str, Any]) -> str:
    """A TOML document for a plain nested dict (e.g. ``RunConfig.raw``).

    Tables become ``[a.b]`` sections, lists of tables ``[[a]]`` sections, other lists
    inline arrays; floats are written with ``repr`` (exact round trip), nan/inf as TOML's
    nan/inf. None has no TOML form and raises TypeError."""
    if not isinstance(data, Mapping):
        raise TypeError("dump_toml needs a mapping")
    lines: list[str] = []
    _emit(data, [], lines, None)
    return "\n".join(lines) + "\n"
