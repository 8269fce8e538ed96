"""A run folder's signals in the formats the field's tools read: MATLAB ``.mat``, HDF5, CSV, Parquet.

Every format carries the same names as everywhere (``ema1/rod/position_m``: the signal table,
:mod:`rigsim.engine.signals`), each signal's unit and description (from the folder's ``signals.json``), the
controllers' series on their own time bases (``series.npz``: the GRNN's weights), and the run's
scenario, rig parameters and metrics:

- ``mat`` (scipy): structs by path, ``signals.ema1.rod.position_m``, with ``units`` and
  ``descriptions`` structs of the same shape, ``series`` likewise, and ``scenario_toml``,
  ``rig_toml``, ``metrics_json`` as strings (MATLAB: ``r = load("run.mat"); plot(r.signals.time_s,
  r.signals.force_fight.true_N)``). Every string is ASCII, which MATLAB and GNU Octave read alike
  (Octave cuts a non-ASCII string of the file short): units and descriptions transliterated by
  :func:`ascii_text` (``N·m`` -> ``N*m``, ``δ`` -> ``delta``), the TOML and JSON texts with their
  non-ASCII characters as ``\\u`` escapes (:func:`ascii_escaped`: a TOML or JSON parser reads the same values);
- ``h5`` (h5py, ``pip install rigsim[export]``): a dataset per signal at its path under ``/signals`` and
  ``/series``, attributes ``unit`` and ``description``; the scenario, rig and metrics as attributes of ``/``;
- ``csv``: the log-rate signals, one column each headed by its name alone (the Python key:
  ``pandas.read_csv`` gives the columns as named everywhere), values to 17 digits (exact); beside it
  ``<stem>.units.csv`` (:func:`units_path`): ``name,unit,description``, a row per column;
- ``parquet`` (pyarrow): the log-rate signals, unit and description in each field's metadata, the
  scenario, rig and metrics in the schema's.

A staged run folder exports one file per stage. The file appears whole or not at all (written aside,
then renamed).
"""

from __future__ import annotations

import csv
import json
import re
import unicodedata
from pathlib import Path
import tomllib

import numpy as np

from rigsim.base.files import whole
from rigsim.base.errors import OutputError, ScenarioError

FORMATS = ("mat", "h5", "csv", "parquet")
_IDENT = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,62}$")  # a MATLAB field name


def run_folders(folder: Path) -> list[Path]:
    """The folder itself for a single run; its stage folders for a staged one (in their order)."""
    folder = Path(folder)
    if (folder / "signals.npz").exists():
        return [folder]
    stages = []
    if (folder / "scenario.toml").exists():  # the stages in the scenario's order
        try:
            names = [st["name"] for st in tomllib.loads((folder / "scenario.toml").read_text()).get("stages", [])]
        except (tomllib.TOMLDecodeError, KeyError, TypeError, UnicodeDecodeError):
            names = []
        stages = [folder / n for n in names if (folder / n / "signals.npz").exists()]
    if not stages:
        raise ScenarioError(f"{folder}: not a rigsim run folder (no signals.npz, no stage folders with one)")
    return stages


def load(folder: Path) -> dict:
    """A run folder's content: signals, series, catalogue (by name), scenario, rig and metrics texts."""
    folder = Path(folder)
    with np.load(folder / "signals.npz") as z:
        signals = {k: z[k] for k in z.files}
    series = {}
    if (folder / "series.npz").exists():
        with np.load(folder / "series.npz") as z:
            series = {k: z[k] for k in z.files}
    cat_path = folder / "signals.json"
    catalogue = {r["name"]: r for r in json.loads(cat_path.read_text())} if cat_path.exists() else {}
    text = lambda name: (folder / name).read_text() if (folder / name).exists() else ""  # noqa: E731
    return dict(signals=signals, series=series, catalogue=catalogue, scenario_toml=text("scenario.toml"),
                rig_toml=text("rig.toml"), metrics_json=text("metrics.json"))


def _unit(run: dict, name: str) -> tuple[str, str]:
    row = run["catalogue"].get(name, {})
    return row.get("unit", ""), row.get("description", "")


def _nest(flat: dict) -> dict:
    """{"a/b/c": v} -> {"a": {"b": {"c": v}}}, each part a MATLAB field name."""
    out: dict = {}
    for name, v in flat.items():
        parts = name.split("/")
        bad = [p for p in parts if not _IDENT.match(p)]
        if bad:
            raise ScenarioError(f"export: signal {name!r} has a part that is not a MATLAB name ({bad[0]!r})")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    return out


# ascii_text's table: the signs of the catalogue's units and descriptions by what reads the same in ASCII
# (µ and the Greek mu as the SI prefix u, Σ as the sum it stands for); a Greek letter not here is its name
# (δ -> delta, Δ -> Delta), a letter with an accent its letter (a mark of _MARKS over it appended),
# anything else <U+XXXX>
ASCII_TABLE = {
    "·": "*", "×": "x", "−": "-", "–": "-", "—": "-", "µ": "u", "μ": "u", "°": "deg", "½": "1/2", "±": "+/-",
    "≈": "~", "≤": "<=", "≥": ">=", "≠": "!=", "→": "->", "←": "<-", "…": "...",
    "∫": "int", "∂": "d", "√": "sqrt", "‖": "||", "⟨": "<", "⟩": ">", "∘": "o", "Σ": "Sum", "∞": "inf",
}
# superscripts and subscripts: a run of them after one ^ or _ (s⁻¹ -> s^-1, ω₀ -> omega_0)
_SCRIPTS = {**{c: ("^", v) for c, v in zip("⁰¹²³⁴⁵⁶⁷⁸⁹⁻⁺ᵀ", "0123456789-+T")},
            **{c: ("_", v) for c, v in zip("₀₁₂₃₄₅₆₇₈₉₋₊", "0123456789-+")}}
_MARKS = {"\u0302": "_hat", "\u0304": "_bar", "\u0307": "_dot", "\u0308": "_ddot"}  # x̂ -> x_hat


def ascii_text(text: str) -> str:
    """``text`` in ASCII, for files read where non-ASCII text is not (the ``.mat`` export: GNU Octave):
    :data:`ASCII_TABLE`'s signs (``N·m`` -> ``N*m``), superscripts after ``^`` and subscripts after ``_``
    (``s⁻¹`` -> ``s^-1``), a Greek letter by its name (``δ`` -> ``delta``),
    an accented letter by its letter (a hat, bar or dots over it as ``_hat``, ``_bar``, ``_dot``,
    ``_ddot``), any other character as ``<U+XXXX>``."""
    out, script = [], None
    for c in unicodedata.normalize("NFD", text):
        if c in _SCRIPTS:
            sign, v = _SCRIPTS[c]
            out.append(v if script == sign else sign + v)
            script = sign
            continue
        script = None
        if c.isascii():
            out.append(c)
        elif c in ASCII_TABLE:
            out.append(ASCII_TABLE[c])
        elif c in _MARKS:
            out.append(_MARKS[c])
        elif unicodedata.combining(c):
            continue  # an accent: the letter alone
        elif (name := unicodedata.name(c, "")).startswith(("GREEK SMALL LETTER ", "GREEK CAPITAL LETTER ")):
            letter = name.split(" LETTER ", 1)[1].split()[-1].lower()  # FINAL SIGMA -> sigma
            out.append(letter if "SMALL" in name else letter.capitalize())
        else:
            out.append(f"<U+{ord(c):04X}>")
    return "".join(out)


def ascii_escaped(text: str, language: str) -> str:
    """A TOML or JSON text (``language``) of rigsim's, whose non-ASCII characters are all inside strings,
    in ASCII: each such character as its escape, ``\\uXXXX`` (beyond U+FFFF: TOML's ``\\UXXXXXXXX``,
    JSON's pair of ``\\u``), so that a parser of the language reads the same values."""
    out = []
    for c in text:
        o = ord(c)
        if o < 0x80:
            out.append(c)
        elif o < 0x10000:
            out.append(f"\\u{o:04x}")
        elif language == "toml":
            out.append(f"\\U{o:08x}")
        else:
            hi, lo = divmod(o - 0x10000, 0x400)
            out.append(f"\\u{0xD800 + hi:04x}\\u{0xDC00 + lo:04x}")
    return "".join(out)


def _write_mat(run: dict, path: Path) -> None:
    with open(path, "wb") as f:  # a file object: savemat would append ".mat" to the temporary name
        _savemat(f, run)


def _savemat(f, run: dict) -> None:
    from scipy.io import savemat  # scipy: loaded only where needed

    names = list(run["signals"]) + list(run["series"])
    savemat(f, {
        "signals": _nest(run["signals"]),
        "series": _nest(run["series"]) if run["series"] else {},
        "units": _nest({n: ascii_text(_unit(run, n)[0]) for n in names}),
        "descriptions": _nest({n: ascii_text(_unit(run, n)[1]) for n in names}),
        **{k: ascii_escaped(run[k], k.rsplit("_", 1)[1]) for k in ("scenario_toml", "rig_toml", "metrics_json")},
    }, long_field_names=True, do_compression=True, oned_as="column")


def _write_h5(run: dict, path: Path) -> None:
    try:
        import h5py  # h5py: loaded only where needed
    except ImportError:
        raise ScenarioError("export --format h5 needs h5py: pip install 'rigsim[export]'") from None
    with h5py.File(path, "w") as f:
        for group, data in (("signals", run["signals"]), ("series", run["series"])):
            for name, v in data.items():
                ds = f.create_dataset(f"{group}/{name}", data=v, compression="gzip")
                ds.attrs["unit"], ds.attrs["description"] = _unit(run, name)
        for key in ("scenario_toml", "rig_toml", "metrics_json"):
            f.attrs[key] = run[key]


def _columns(run: dict) -> list[str]:
    names = list(run["signals"])
    return ["time_s"] + [n for n in names if n != "time_s"]


def units_path(csv_path: Path) -> Path:
    """The units of a CSV export, beside it: ``run.csv`` -> ``run.units.csv``."""
    csv_path = Path(csv_path)
    return csv_path.with_name(f"{csv_path.stem}.units{csv_path.suffix or '.csv'}")


def _write_csv(run: dict, path: Path) -> None:
    cols = _columns(run)
    data = np.column_stack([run["signals"][n] for n in cols])
    np.savetxt(path, data, delimiter=",", header=",".join(cols), comments="", fmt="%.17g")


def _write_csv_units(run: dict, path: Path) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["name", "unit", "description"])
        w.writerows([n, *_unit(run, n)] for n in _columns(run))


def _write_parquet(run: dict, path: Path) -> None:
    import pyarrow as pa  # pyarrow: loaded only where needed
    import pyarrow.parquet as pq  # pyarrow: loaded only where needed

    cols = _columns(run)
    fields = [pa.field(n, pa.float64(), metadata={"unit": _unit(run, n)[0], "description": _unit(run, n)[1]})
              for n in cols]
    schema = pa.schema(fields, metadata={k: run[k] for k in ("scenario_toml", "rig_toml", "metrics_json")})
    pq.write_table(pa.table([run["signals"][n] for n in cols], schema=schema), path)


_WRITERS = {"mat": _write_mat, "h5": _write_h5, "csv": _write_csv, "parquet": _write_parquet}
_BESIDE = {"csv": ((units_path, _write_csv_units),)}  # files beside a format's file: (its path, its writer)


def export(folder: Path, fmt: str = "mat", out: Path | None = None, force: bool = False) -> list[Path]:
    """Export a run folder (each stage of a staged one); returns the files written (a CSV, then its units
    beside it). ``out``: the file (a single run) or the folder for the files (default: beside the
    signals, ``run.<fmt>``). A file that exists is replaced only with ``force``; without it nothing is
    written."""
    if fmt not in FORMATS:
        raise ScenarioError(f"export: format {fmt!r} is not one of {', '.join(FORMATS)}")
    folders = run_folders(Path(folder))
    plan = []
    for sub in folders:
        folder_out = None  # a folder --out, made once nothing is in the way
        if out is None:
            path = sub / f"run.{fmt}"
        elif len(folders) == 1 and Path(out).suffix:
            path = Path(out)
        else:
            folder_out = Path(out)
            path = folder_out / f"{sub.name}.{fmt}"
        targets = ((path, _WRITERS[fmt]),) + tuple((where(path), w) for where, w in _BESIDE.get(fmt, ()))
        for target, _ in targets:
            if not force and (target.exists() or target.is_symlink()):
                raise ScenarioError(f"export: {target} exists (--force replaces it)")
        plan.append((sub, folder_out, targets))
    written = []
    for sub, folder_out, targets in plan:
        if folder_out is not None:
            folder_out.mkdir(parents=True, exist_ok=True)
        run = load(sub)
        for target, writer in targets:
            try:
                with whole(target) as tmp:
                    writer(run, tmp)
            except OSError as exc:
                raise OutputError(f"export: cannot write {target}: {exc.strerror or exc}") from None
            written.append(target)
    return written
