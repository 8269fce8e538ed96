"""Scenario files: a typed, validated TOML schema.

A scenario names what is simulated: duration, seed, rig parameter overrides, the rod position and
hinge-moment trajectories, the injected imperfections (with their ground truth), sensor noise on/off
and the log rate. Unknown keys and non-physical values are errors naming the file and the field.
``--set key=value`` overrides use dotted keys (``--set imperfections.ema1.lvdt_offset_m=2e-5``).
"""

from __future__ import annotations

import math
import re
import unicodedata
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Literal
import copy
import difflib
import typing

from pydantic import (BaseModel, ConfigDict, Field, field_validator, NonNegativeInt, PositiveFloat, PrivateAttr, ValidationError,
                      model_validator)
from pydantic_core import PydanticCustomError

from rigsim.base.errors import ScenarioError
from rigsim.base.schema import Strict, UserObject
from rigsim.model.faults import FAULT_KINDS, Fault, Monitors
from rigsim.model.imperfections import EmaImperfections, Imperfections
from rigsim.model.params import RigParameters, load_rig
from rigsim.model.trajectory import Constant, Trajectory
from rigsim.simulation import registry

REPO_ROOT = Path(__file__).resolve().parents[2]  # a source tree's root (the Ray workers' PYTHONPATH)
SCENARIO_DIR = Path(str(resources.files("rigsim.scenarios")))  # the shipped scenarios; sweeps in its sweeps/


class SensorOptions(Strict):
    noise: bool = Field(True, description="random sensor noise on (seeded from the scenario seed)")
    quantization: bool = True


class CustomController(UserObject):
    """A user's force-fight controller (``rigsim.simulation.controller``): ``object`` names an importable
    ``module:object`` factory, called with the rig context and ``settings``."""


class ControllerSettings(Strict):
    """``[controllers]``: the force-fight controllers and what the rig computer does with their corrections.

    Beside the fields below, one table per registered controller (:mod:`rigsim.simulation.registry`),
    ``[controllers.<name>]``, validated by that controller's own settings model; a registered controller
    the scenario does not mention has its defaults (off). ``tables()`` gives them all, by name."""

    model_config = ConfigDict(extra="allow")  # the registered controllers' tables; validated below

    custom: list[CustomController] = Field(default_factory=list, description="user controllers after the registered ones")
    force_fight_reference: Trajectory = Field(default_factory=Constant,
                                              description="ΔF* = F_1 - F_2 demanded of the feedback [N]")
    split_ema1: float = Field(0.5, ge=0.0, le=1.0, description=(
        "share of a force-fight correction Δx* on EMA 1's position reference (+split·Δx*; EMA 2's: "
        "-(1-split)·Δx*); 0.5 leaves the mean position, hence the surface, alone. Two EMAs only"))

    @model_validator(mode="after")
    def _tables_valid(self) -> "ControllerSettings":
        given, known = dict(self.__pydantic_extra__ or {}), registry.switchable()
        errors: list = [{"type": PydanticCustomError("unknown_controller", "no controller is registered as "
                                                     "'{name}' (registered: {known}; a user's own controller: "
                                                     "[[controllers.custom]])", {"name": k, "known": ", ".join(known)}),
                         "loc": (k,), "input": v} for k, v in given.items() if k not in known]
        tables = {}
        for name in known:
            try:
                tables[name] = registry.settings_model(name).model_validate(given.get(name, {}))
            except ValidationError as exc:
                errors += [{**e, "loc": (name, *e["loc"])} for e in exc.errors()]
        if errors:
            raise ValidationError.from_exception_data(type(self).__name__, errors)
        self.__pydantic_extra__.clear()
        self.__pydantic_extra__.update(tables)  # in loop order
        return self

    def tables(self) -> dict[str, Strict]:
        """Every registered controller's validated table, by name, in loop order."""
        return dict(self.__pydantic_extra__)

    @classmethod
    def table_model(cls, name: str) -> type[BaseModel] | None:
        """The model of table ``name`` (None: no registered controller of that name)."""
        return registry.settings_model(name) if name in registry.switchable() else None


class Stage(Strict):
    """One stage of a staged scenario: the base scenario with ``set`` overrides (dotted keys, as --set).

    Stages run in order; with ``weights = "previous"`` a stage's GRNN starts from the weights the
    previous stage ended with (the network re-adapts), with ``"scenario"`` from the scenario's own.
    """

    name: str = Field(pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")  # a folder name: no '..', no '/', not hidden
    set: dict[str, Any] = Field(default_factory=dict)
    weights: Literal["previous", "scenario"] = "previous"


class Scenario(Strict):
    """One simulated experiment on the rig."""

    _origins: dict[str, str] = PrivateAttr(default_factory=dict)  # dotted field -> where it is set (messages)

    name: str
    description: str = ""
    duration_s: PositiveFloat = Field(description="simulated time [s]")
    seed: NonNegativeInt = 0
    log_rate_Hz: PositiveFloat = Field(1000.0, description="rate of the logged signals [Hz]")
    start: Literal["equilibrium", "rest"] = Field(
        "equilibrium", description="the rig at t = 0: static equilibrium under the t = 0 references and hinge moment "
        "(rigsim.model.equilibrium), or at rest with every spring unloaded and every loop at zero")
    rig: dict[str, Any] = Field(default_factory=dict, description="overrides of the default rig parameters")
    position: Trajectory = Field(default_factory=Constant, description="common rod position reference x*_rod [m]")
    hinge_moment: Trajectory = Field(default_factory=Constant, description="hinge moment T_h [N*m], + drives delta +")
    position_difference: Trajectory = Field(
        default_factory=Constant,
        description="Δx*_rod [m] added as +Δ/2 to EMA 1's and -Δ/2 to EMA 2's position reference (open-loop test input)")
    imperfections: Imperfections = Imperfections()
    sensors: SensorOptions = SensorOptions()
    controllers: ControllerSettings = Field(default_factory=ControllerSettings)
    faults: list[Fault] = Field(default_factory=list, description="faults injected while the rig runs (rigsim.model.faults)")
    monitors: Monitors = Monitors()
    stages: list[Stage] = Field(default_factory=list, description="run the scenario as a sequence of stages")

    @field_validator("name", "description")
    @classmethod
    def _printable(cls, text: str, info) -> str:
        # a name reaches terminals, folder names and logs: control characters (escape sequences) are refused;
        # a description may span lines
        allowed = "\n\t" if info.field_name == "description" else ""
        bad = [c for c in text if unicodedata.category(c) in ("Cc", "Cf") and c not in allowed]
        if bad:
            raise ValueError(f"control character {bad[0]!r} (U+{ord(bad[0]):04X}): names and descriptions are "
                             "printable text")
        return text

    @model_validator(mode="after")
    def _rig_valid(self) -> "Scenario":
        try:
            rig = load_rig(self.rig)
        except ValidationError as exc:
            raise ValueError(_format_errors(exc, prefix="rig", model=RigParameters)) from None
        extra = [e for e in Imperfections.model_fields
                 if int(e[3:]) > rig.ema_count and self.imperfections.of(e) != EmaImperfections()]
        if extra:
            raise ValueError(f"field 'imperfections.{extra[0]}': the rig has {rig.ema_count} EMAs (rig.ema_count)")
        for e in Imperfections.model_fields:
            lc = self.imperfections.of(e).load_cell_offset_N
            if abs(lc) >= rig.ema.stall_force_N:  # a reading beyond what the actuator can push
                raise ValueError(f"field 'imperfections.{e}.load_cell_offset_N': {lc:g} N is beyond the EMA's stall "
                                 f"force ({rig.ema.stall_force_N:.4g} N, rig.ema.motor and rig.ema.drivetrain)")
            off = self.imperfections.of(e).lvdt_offset_m
            if abs(off) >= rig.ema.stroke_limit_m:  # the loop would drive the rod into its end stop
                raise ValueError(f"field 'imperfections.{e}.lvdt_offset_m': {off:g} m is beyond the stroke "
                                 f"(rig.ema.stroke_limit_m = {rig.ema.stroke_limit_m:g} m)")
        for k, f in enumerate(self.faults):
            if f.ema > rig.ema_count:
                raise ValueError(f"field 'faults[{k}].ema': EMA {f.ema} of a rig of {rig.ema_count} EMAs (rig.ema_count)")
            if f.kind == "resolver" and not rig.ema.motor.d_axis:
                raise ValueError(f"field 'faults[{k}].kind': a resolver loss puts the ECU's frame off the rotor's, "
                                 "which needs the motor's d axis (rig.ema.motor.d_axis = true)")
            if f.kind == "motor" and sum(g.kind == "motor" and g.ema == f.ema for g in self.faults) > 1:
                raise ValueError(f"field 'faults[{k}]': one motor fault per EMA (EMA {f.ema} has several)")
            t_rig = 1.0 / rig.rates.rig_rate_Hz  # a fault applies at the first rig tick at or after its onset
            applied = math.ceil(f.onset_s / t_rig - 1e-9) * t_rig
            if applied > self.duration_s - t_rig + 1e-12:
                raise ValueError(f"field 'faults[{k}].onset_s': {f.onset_s:g} s is not within the run: a fault applies "
                                 f"at the first rig tick at or after its onset ({applied:g} s), and the last tick is "
                                 f"at {self.duration_s - t_rig:g} s (duration_s, rig.rates.rig_rate_Hz)")
        on = [n for n, t in self.controllers.tables().items() if t.enabled]
        if rig.ema_count < 2 and on:
            raise ValueError(f"field 'controllers.{on[0]}.enabled': force-fight compensation needs at least two "
                             "EMAs (rig.ema_count)")
        if rig.ema_count != 2 and self.controllers.split_ema1 != 0.5:
            raise ValueError("field 'controllers.split_ema1': an uneven split is defined for two EMAs only")
        return self

    @model_validator(mode="after")
    def _stages_valid(self) -> "Scenario":
        names = [st.name for st in self.stages]
        if len(set(names)) != len(names):
            raise ValueError(f"stages: names must be unique (got {names})")
        for i, st in enumerate(self.stages):
            if any(k == "stages" or k.startswith("stages.") for k in st.set):
                raise ValueError(f"stages[{i}] ({st.name}): a stage cannot set stages")
            try:
                self.stage_scenario(i)
            except ScenarioError as exc:
                raise ValueError(f"stages[{i}] ({st.name}): {exc}") from None
        return self

    def stage_scenario(self, index: int) -> "Scenario":
        """The scenario of stage ``index``: this one without stages, with the stage's overrides."""
        st = self.stages[index]
        base = self.model_dump(mode="json", exclude_none=True)
        base.pop("stages", None)
        data = apply_overrides(base, [(k.split("."), v) for k, v in st.set.items()])
        data["name"] = f"{self.name}/{st.name}"
        return scenario_from_dict(data, source="set")

    def origin_of(self, field: str) -> str:
        """Where a field's value came from (the scenario file, a base it extends, ``--set key=value``)."""
        return origin_of(field, self._origins or {"": self.name})

    def field_error(self, field: str, message: str) -> ScenarioError:
        """The error for a field found wrong after validation (when the run is built): ``source: field: message``."""
        return ScenarioError(f"{self.origin_of(field)}: {field}: {message}")

    def rig_parameters(self) -> RigParameters:
        return load_rig(self.rig)

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json", exclude_none=True)


def _format_errors(exc: ValidationError, prefix: str = "", origins: dict[str, str] | None = None,
                   model: type[BaseModel] | None = None) -> str:
    """The errors of a validation, one ``field 'a.b': message`` each; with ``origins`` (dotted key -> where
    it is set: a file, ``--set key=value``) each is prefixed by where its value came from, and with
    ``model`` an unknown field gets the closest known names ("did you mean")."""
    parts = []
    for err in exc.errors():
        loc = field_path([p for k, p in enumerate(err["loc"]) if not _is_tag(err["loc"], k)])
        if prefix:
            loc = f"{prefix}.{loc}" if loc else prefix
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown field"
            if model is not None:
                near = _near_fields(model, [str(p) for p in err["loc"]])
                if near:
                    msg += f" (did you mean {' or '.join(repr(n) for n in near)}?)"
        text = f"field '{loc}': {msg}" if loc else msg
        if origins is not None:
            named = loc or (re.search(r"field '([^']+)'", msg) or [None, ""])[1]
            text = f"{origin_of(named, origins)}: {text}"
        parts.append(text)
    return "; ".join(parts)


def field_path(loc) -> str:
    """A field's name from its location parts: ``faults[0].ema`` (a list index in brackets)."""
    out = ""
    for p in loc:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def origin_of(field: str, origins: dict[str, str]) -> str:
    """Where the value of a field (``a.b``, ``faults[0].ema``) came from: the longest of its prefixes that
    is set somewhere (``--set rig.rates={...}`` sets every field below it; ``--set faults=[...]`` every
    fault), else the scenario itself (``origins[""]``)."""
    below = sorted({o for k, o in origins.items() if k.startswith(field + ".") and o.startswith("--set")})
    if below:  # a field set in parts, some from the command line: those are the likelier culprits
        return ", ".join(below)
    tokens = re.findall(r"\[\d+\]|[^.\[\]]+", field)
    prefixes, key = [], ""
    for tok in tokens:
        key += tok if tok.startswith("[") or not key else "." + tok
        prefixes.append(key)
    for key in reversed(prefixes):
        if key in origins:
            return origins[key]
    return origins.get("", "<scenario>")


def _near_fields(model: type[BaseModel], loc: list[str]) -> list[str]:
    """The known field names closest to the unknown last part of ``loc`` in the model it belongs to."""
    node: Any = model
    for part in loc[:-1]:
        fields = getattr(node, "model_fields", None)
        table = getattr(node, "table_model", None)
        if fields is not None and part not in fields and table is not None and table(part) is not None:
            node = table(part)  # a registered controller's table
            continue
        if fields is None or part not in fields:
            if isinstance(node, type) and issubclass(node, BaseModel) and part in _UNION_TAGS:
                continue
            return []
        ann = fields[part].annotation
        models = [a for a in (typing.get_args(ann) or (ann,)) if isinstance(a, type) and issubclass(a, BaseModel)]
        if not models:
            return []
        node = models[0]
    fields = getattr(node, "model_fields", {})
    return difflib.get_close_matches(loc[-1], list(fields), n=2, cutoff=0.6)


_UNION_TAGS = {"constant", "step", "piecewise_linear", "sine", "chirp", "sum"}  # the trajectories' kinds


def _is_tag(loc: tuple, k: int) -> bool:
    """Whether ``loc[k]`` is a tagged union's tag pydantic puts in an error's location: a trajectory's
    kind, or a fault's kind right after its index in ``faults`` (not a field named alike: rig.ema.motor)."""
    p = loc[k]
    return isinstance(p, str) and (p in _UNION_TAGS or (p in FAULT_KINDS and k > 0 and isinstance(loc[k - 1], int)))


def parse_override(item: str) -> tuple[list[str], Any]:
    """``a.b.c=value`` -> (['a','b','c'], value); value parsed as a TOML value, else a string."""
    shown = repr(item) if len(item) <= 120 else repr(item[:100]) + f" ... ({len(item)} characters)"
    if "=" not in item:
        raise ScenarioError(f"--set {shown}: expected key=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ScenarioError(f"--set {shown}: malformed key")
    try:
        doc = tomllib.loads(f"v = {raw.strip()}")
    except tomllib.TOMLDecodeError:
        if "\n" in raw or "\r" in raw:
            raise ScenarioError(f"--set {shown}: one key=value per --set (a line break in the value)") from None
        return key.split("."), raw.strip()
    except ValueError as exc:  # valid TOML that Python cannot hold (an integer of over 4300 digits)
        raise ScenarioError(f"--set {shown}: {exc}") from None
    if list(doc) != ["v"]:
        raise ScenarioError(f"--set {shown}: one key=value per --set (the value sets "
                            f"{', '.join(repr(k) for k in doc if k != 'v')} too)")
    return key.split("."), doc["v"]


_INDEXED = re.compile(r"^(?P<key>[^\[\]]+)\[(?P<index>\d+)\]$")


def key_part(part: str) -> tuple[str, int | None]:
    """A part of a dotted key: a table's key, or an entry of a list by its index from 0
    (``custom[0]`` in ``controllers.custom[0].settings.k_i``): (key, index or None)."""
    m = _INDEXED.match(part)
    return (m["key"], int(m["index"])) if m else (part, None)


def apply_overrides(data: dict[str, Any], overrides: list) -> dict[str, Any]:
    """Overrides: ``key=value`` strings (the CLI's --set) or (key path, value) pairs. A part ``name[k]`` of
    the key is entry k of the list ``name`` (``controllers.custom[0].settings.k_i``: one setting of the
    first user controller, the entry itself given elsewhere)."""
    data = copy.deepcopy(data)
    for item in overrides:
        path, value = parse_override(item) if isinstance(item, str) else item
        what = item if isinstance(item, str) else ".".join(path)
        node = data
        for part in path[:-1]:
            key, index = key_part(part)
            if index is None:
                nxt = node.setdefault(key, {})
            else:
                nxt = _entry(node, key, index, what)
            if not isinstance(nxt, dict):
                raise ScenarioError(f"override {what!r}: '{part}' is not a table")
            node = nxt
        key, index = key_part(path[-1])
        if index is None:
            node[key] = value
        else:
            _entry(node, key, index, what)
            node[key][index] = value
    return data


def _entry(node: dict, key: str, index: int, what: str):
    """Entry ``index`` of the list ``node[key]`` (an override's ``key[index]``)."""
    seq = node.get(key)
    if not isinstance(seq, list) or index >= len(seq):
        have = f"{len(seq)} entries" if isinstance(seq, list) else "no list"
        raise ScenarioError(f"override {what!r}: '{key}' has no entry {index} ({have}; give the list first)")
    return seq[index]


def scenario_from_dict(data: dict[str, Any], source: str = "<scenario>",
                       origins: dict[str, str] | None = None) -> Scenario:
    """A validated scenario; ``origins``: where each field is set (:func:`origin_of`), for the messages
    (then each error names its own source instead of ``source``)."""
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        if origins is not None:
            raise ScenarioError(_format_errors(exc, origins=origins, model=Scenario)) from None
        raise ScenarioError(f"{source}: {_format_errors(exc, model=Scenario)}") from None
    except ValueError as exc:  # raised by our own validators outside pydantic's wrapping
        raise ScenarioError(f"{source}: {exc}") from None
    sc._origins = dict(origins or {"": source})
    return sc


def _record_origins(data: dict, origin: str, origins: dict[str, str], prefix: str = "", replace: bool = False) -> None:
    """Record ``origin`` for every key of ``data`` (dotted, below ``prefix``). A value that is not a table,
    or any value when ``replace`` (an override replaces a table whole), drops what is recorded below it;
    a file's table merges key by key into its base's."""
    for k, v in data.items():
        key = f"{prefix}{k}"
        if replace or not isinstance(v, dict):
            for old in [o for o in origins if o.startswith(key + ".")]:
                del origins[old]
        origins[key] = origin
        if isinstance(v, dict):
            _record_origins(v, origin, origins, key + ".")


def _overridden(data: dict[str, Any], overrides: list[str], origins: dict[str, str]) -> dict[str, Any]:
    """``data`` with the command line's ``--set`` overrides applied, each recorded in ``origins`` as the
    source of what it sets (a table it sets replaces the one below whole)."""
    for item in overrides:
        keys, value = parse_override(item)
        _record_origins({".".join(keys): value}, f"--set {item}", origins, replace=True)
    return apply_overrides(data, overrides)


def read_scenario_dict(path: str | Path, _seen: tuple = (), origins: dict[str, str] | None = None) -> dict[str, Any]:
    """The raw table of a scenario file. ``extends = "other"`` (a shipped name, or a path relative to
    this file) starts from that scenario: tables merge key by key, other values (and lists, such as
    stages) replace the base's. ``origins``, when given, receives the file each key is set in."""
    path = resolve_scenario_path(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not UTF-8 text (TOML is UTF-8): byte {exc.start} is {exc.object[exc.start:exc.start + 1]!r}") from None
    except ValueError as exc:  # not TOML, or TOML that Python cannot hold (an integer of over 4300 digits)
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror}") from None
    base = data.pop("extends", None)
    if base is None:
        if origins is not None:
            _record_origins(data, str(path), origins)
        return data
    if not isinstance(base, str):
        raise ScenarioError(f"{path}: field 'extends': expected a scenario name or path")
    if path.resolve() in _seen:
        raise ScenarioError(f"{path}: field 'extends': circular ({' -> '.join(str(p) for p in _seen)})")
    rel = path.parent / base
    base_path = rel if rel.exists() else base
    try:
        merged = _merge(read_scenario_dict(base_path, _seen + (path.resolve(),), origins), data)
    except ScenarioError as exc:
        raise ScenarioError(f"{exc} (the base that {path} field 'extends' names)") from None
    if origins is not None:
        _record_origins(data, str(path), origins)
    return merged


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_scenario(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    """Read, override and validate a scenario file."""
    path = resolve_scenario_path(path)
    origins = {"": str(path)}
    data = resolve_paths(_overridden(read_scenario_dict(path, origins=origins), overrides or [], origins), origins)
    # the command line wins over a stage's own overrides: --set duration_s=1 shortens every stage
    stage_wide = [o for o in (overrides or []) if not o.strip().startswith("stages")]
    for st in data.get("stages", []) if isinstance(data.get("stages"), list) else []:
        if isinstance(st, dict) and stage_wide:
            st["set"] = dict(st.get("set", {}))
            for item in stage_wide:
                keys, value = parse_override(item)
                st["set"][".".join(keys)] = value
    return scenario_from_dict(data, source=str(path), origins=origins)


def path_fields() -> list[str]:
    """The dotted fields that name a file: the registered controllers' ``path_fields``."""
    return registry.path_fields()


def path_field_slots(data: dict[str, Any]):
    """(dotted field, the table that holds it, its key) of every path field (:func:`path_fields`) that the
    nested scenario table ``data`` sets to a string."""
    for field in path_fields():
        *head, last = field.split(".")
        node = data
        for part in head:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict) and isinstance(node.get(last), str):
            yield field, node, last


def resolve_paths(data: dict[str, Any], origins: dict[str, str]) -> dict[str, Any]:
    """``data`` with every path field (:func:`path_fields`) made absolute: relative to the scenario file
    that set it (an override: to the working directory), so that a scenario runs the same from any
    working directory."""
    for field, node, last in path_field_slots(data):
        p = Path(node[last]).expanduser()
        origin = origin_of(field, origins)
        if not p.is_absolute() and not origin.startswith("--set") and Path(origin).exists():
            p = Path(origin).resolve().parent / p
        node[last] = str(p.resolve()) if not p.is_absolute() else str(p)
    return data


def default_scenario(overrides: list[str] | None = None) -> Scenario:
    """A scenario of defaults only (the default rig, no references), with ``--set`` overrides."""
    origins = {"": "the default scenario"}
    return scenario_from_dict(_overridden({"name": "default", "duration_s": 1.0}, overrides or [], origins),
                              origins=origins)


def resolve_scenario_path(path: str | Path) -> Path:
    """A path as given, or the name of a shipped scenario (``uncompensated``)."""
    p = Path(path)
    if p.exists():
        return p
    shipped = SCENARIO_DIR / (p.name if p.suffix == ".toml" else f"{p.name}.toml")
    if shipped.exists():
        return shipped
    raise ScenarioError(f"{path}: no such scenario file (shipped: {', '.join(shipped_scenarios())})")


def shipped_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
