"""Session files: find, parse, override (``--set``) and validate a ``sessions/NAME.toml``.

Every problem becomes one ``ConfigError`` whose message names the file, the key (or line) and what
was expected, so the CLI can print it on one line and exit 2.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

from surgapp.errors import ConfigError
from surgapp.validation import nearest

if TYPE_CHECKING:
    from surgapp.plugin.discovery import Catalog

REPO_SESSIONS = Path(__file__).resolve().parents[2] / "sessions"

_TOP_KEYS: dict[str, type] = {"name": str, "plugin": str, "seed": int, "description": str, "devices": dict,
                              "sim": dict, "params": dict, "output": dict, "allow_motion": bool, "registry": dict}
_REQUIRED = ("name", "plugin", "seed")
_OUTPUT_KEYS: dict[str, type] = {"ar_frames": bool, "ar_every": int}
_REGISTRY_KEYS: dict[str, type] = {"load": list}
_TYPE_NAMES = {str: "a string", int: "an integer", bool: "true or false", dict: "a table", float: "a number"}
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_BARE_WORD = re.compile(r"^[A-Za-z_][A-Za-z0-9_.:/+-]*$")


@dataclass(frozen=True)
class SessionConfig:
    """A validated session: what the runner needs, with the plugin's params already resolved (defaults filled)."""

    name: str
    plugin: str
    seed: int
    description: str = ""
    devices: dict[str, dict] = field(default_factory=dict)
    sim: dict | None = None
    params: dict = field(default_factory=dict)
    output: dict = field(default_factory=dict)
    path: Path | None = None
    allow_motion: bool = False
    overrides: tuple[str, ...] = ()
    registry: dict = field(default_factory=dict)  # {"load": [frames files]}: calibrations loaded before the run
    notes: tuple[str, ...] = ()  # what loading changed, e.g. keys dropped when --set switched a backend

    def to_dict(self) -> dict:
        """The resolved configuration as plain data (run.json, the GUI's editor)."""
        d = {"name": self.name, "plugin": self.plugin, "seed": self.seed, "description": self.description,
             "devices": self.devices, "params": self.params, "output": self.output,
             "allow_motion": self.allow_motion}
        if self.registry:
            d["registry"] = self.registry
        if self.sim is not None:
            d["sim"] = self.sim
        return d


def find_session(name_or_path: str | Path, *, search: Iterable[Path] | None = None) -> Path:
    """The session file for a path, or for NAME in ``./sessions`` then the repository's ``sessions``."""
    text = str(name_or_path)
    p = Path(text).expanduser()
    looks_like_path = p.suffix == ".toml" or "/" in text or "\\" in text or p.is_file()
    if looks_like_path:
        if p.is_file():
            return p
        if p.suffix == ".toml" and len(p.parts) == 1:  # `surgapp run markers-sim.toml` from anywhere
            for d in _search_dirs(search):
                if (d / p).is_file():
                    return d / p
        raise ConfigError(f"{p}: no such session file" + (" (it is a directory)" if p.is_dir() else ""))
    dirs = _search_dirs(search)
    for d in dirs:
        candidate = d / f"{text}.toml"
        if candidate.is_file():
            return candidate
    known = sorted({f.stem for d in dirs if d.is_dir() for f in d.glob("*.toml")})
    raise ConfigError(f"no session named {text!r}{nearest(text, known)} in {', '.join(map(str, dirs))}; "
                      f"available: {', '.join(known) or 'none'}")


def _search_dirs(search: Iterable[Path] | None) -> list[Path]:
    if search is not None:
        return [Path(d) for d in search]
    dirs = [Path.cwd() / "sessions", REPO_SESSIONS]
    out: list[Path] = []
    for d in dirs:
        if d.resolve() not in [o.resolve() for o in out]:
            out.append(d)
    return out


def load_session(name_or_path: str | Path, overrides: Iterable[str] = (), *, catalog: "Catalog | None" = None,
                 search: Iterable[Path] | None = None) -> SessionConfig:
    """Find, parse, override and validate a session; ConfigError with one clear message on any problem."""
    path = find_session(name_or_path, search=search)
    text = read_text(path)
    doc = parse_toml(text, str(path))
    overrides = tuple(overrides)
    before = _backends(doc)
    set_keys = apply_overrides(doc, overrides)
    switched = {role for role, backend in _backends(doc).items()
                if f"devices.{role}.backend" in set_keys and before.get(role, backend) != backend}
    return validate(doc, path=path, text=text, catalog=catalog, set_keys=set_keys, overrides=overrides,
                    switched=switched)


def _backends(doc: dict) -> dict[str, Any]:
    devices = doc.get("devices")
    if not isinstance(devices, dict):
        return {}
    return {role: t.get("backend") for role, t in devices.items() if isinstance(t, dict)}


def read_text(path: Path) -> str:
    """The file as UTF-8 text; ConfigError for an unreadable, binary or empty file."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the session file ({exc.strerror or exc})") from None
    nul = data.find(b"\x00")
    if nul >= 0:
        raise ConfigError(f"{path}: is a binary file (NUL byte at offset {nul}); "
                          f"expected a TOML text file with name, plugin and seed")
    try:
        text = data.decode("utf-8-sig")  # tolerate the byte-order mark some Windows editors write
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise ConfigError(f"{path}: line {line}: not UTF-8 text (byte 0x{data[exc.start]:02x}); "
                          f"expected a TOML text file") from None
    if not _strip_comments(text).strip():
        raise ConfigError(f"{path}: the session file is empty; expected at least name = \"...\", "
                          f"plugin = \"...\" and seed = <integer>")
    return text


def _strip_comments(text: str) -> str:
    return "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))


def parse_toml(text: str, where: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: TOML syntax error: {exc}") from None


# ---- --set overrides ------------------------------------------------------------------------------
def parse_override(item: str) -> tuple[tuple[str, ...], Any]:
    """``"params.detector=\"kaze\""`` -> (("params", "detector"), "kaze"); ConfigError when malformed.

    The value is TOML.  A bare word that is not TOML (``kaze``, as the shell leaves it after eating the
    quotes) is taken as a string; anything else that is not TOML is an error.
    """
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected KEY=VALUE with a dotted key, e.g. --set seed=7 or "
                          f"--set params.detector='\"kaze\"'")
    key, value = item.split("=", 1)
    key, value = key.strip(), value.strip()
    try:
        parsed_key = tomllib.loads(f"{key} = 0")
    except tomllib.TOMLDecodeError:
        raise ConfigError(f"--set {item!r}: {key!r} is not a valid dotted key; expected e.g. params.detector") from None
    parts = _key_parts(parsed_key)
    if value == "":
        raise ConfigError(f"--set {item!r}: no value after '='; expected a TOML value, e.g. {key}=7 or {key}='\"text\"'")
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError as exc:
        if value.lower() in ("true", "false"):
            raise ConfigError(f"--set {item!r}: TOML booleans are lowercase: {key}={value.lower()} "
                              f"(or {key}='\"{value}\"' for the text)") from None
        if _BARE_WORD.match(value) and value.lower() not in ("inf", "nan"):
            parsed = value
        else:
            msg = str(exc).split(" (at line")[0]
            raise ConfigError(f"--set {item!r}: the value {value!r} is not valid TOML ({msg}); "
                              f"quote strings, e.g. {key}='\"{value}\"'") from None
    return parts, parsed


def _key_parts(d: dict) -> tuple[str, ...]:
    parts = []
    while isinstance(d, dict):
        (k, d), = d.items()
        parts.append(k)
    return tuple(parts)


def apply_overrides(doc: dict, overrides: Iterable[str]) -> set[str]:
    """Apply each ``--set`` to ``doc`` in place; returns the dotted keys they set."""
    done: set[str] = set()
    for item in overrides:
        parts, value = parse_override(item)
        node = doc
        for i, part in enumerate(parts[:-1]):
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {item!r}: {'.'.join(parts[:i + 1])} is {_TYPE_NAMES.get(type(nxt), type(nxt).__name__)} "
                                  f"in the session, not a table")
            node = nxt
        node[parts[-1]] = value
        done.add(".".join(parts))
    return done


# ---- validation ---------------------------------------------------------------------------------
class _Where:
    """Formats 'file: key (line N, or from --set): ...' messages."""

    def __init__(self, path: Path | None, text: str, set_keys: set[str]) -> None:
        self.path, self.text, self.set_keys = path, text, set_keys

    def __call__(self, key: str, msg: str) -> ConfigError:
        origin = ""
        if any(key == k or key.startswith(k + ".") or k.startswith(key + ".") for k in self.set_keys):
            origin = " (from --set)"
        else:
            line = _line_of(self.text, key)
            if line:
                origin = f" (line {line})"
        prefix = f"{self.path}: " if self.path else ""
        return ConfigError(f"{prefix}{key}{origin}: {msg}")


def error_at(cfg: SessionConfig, message: str) -> ConfigError:
    """A problem found after loading (a device backend's or the [sim] table's ``"devices.camera.fps: ..."``)
    as the same 'file: key (line N, or from --set): ...' message that load_session gives."""
    key, sep, rest = message.partition(": ")
    if not (sep and re.fullmatch(r"[A-Za-z0-9_\-.\[\]]+", key)):
        return ConfigError(f"{cfg.path or cfg.name}: {message}")
    text = ""
    if cfg.path is not None:
        try:
            text = cfg.path.read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError):
            pass
    set_keys = {o.split("=", 1)[0].strip() for o in cfg.overrides}
    return _Where(cfg.path, text, set_keys)(key, rest)


def _line_of(text: str, dotted: str) -> int | None:
    """Best-effort line number of a key in TOML text (a header ``[a.b]`` or ``key =`` inside its table)."""
    parts = dotted.split(".")
    table: list[str] = []
    header = re.compile(r"^\s*\[+\s*([^\]]+?)\s*\]+")
    for n, line in enumerate(text.splitlines(), 1):
        m = header.match(line)
        if m:
            table = [p.strip().strip('"\'') for p in m.group(1).split(".")]
            if table == parts:
                return n
            continue
        m = re.match(r"^\s*([A-Za-z0-9_\-.\"' ]+?)\s*=", line)
        if m and table + [p.strip().strip('"\'') for p in m.group(1).split(".")] == parts:
            return n
    return None


def _type_name(t: type) -> str:
    return _TYPE_NAMES.get(t, t.__name__)


def _check_type(where: _Where, key: str, value: Any, expected: type) -> None:
    ok = isinstance(value, expected) and not (expected is int and isinstance(value, bool))
    if not ok:
        raise where(key, f"expected {_type_name(expected)}, got {value!r} ({_type_name(type(value))})")


def validate(doc: dict, *, path: Path | None = None, text: str = "", catalog: "Catalog | None" = None,
             set_keys: set[str] | None = None, overrides: tuple[str, ...] = (),
             switched: set[str] = frozenset()) -> SessionConfig:
    """Check a parsed session against the schema and its plugin; returns the resolved SessionConfig.

    ``switched``: the device roles whose backend ``--set`` changed; the file's keys for the old backend that
    the new one does not take are dropped (said in ``notes``), so switching the backend is enough."""
    where = _Where(path, text, set_keys or set())
    for key in doc:
        if key not in _TOP_KEYS:
            raise where(key, f"unknown key{nearest(key, list(_TOP_KEYS))}; valid top-level keys: "
                             f"{', '.join(_TOP_KEYS)}")
    for key in _REQUIRED:
        if key not in doc:
            example = "0" if key == "seed" else '"..."'
            raise where(key, f"missing; a session needs {', '.join(_REQUIRED)} (e.g. {key} = {example})")
    for key, value in doc.items():
        _check_type(where, key, value, _TOP_KEYS[key])
    if not _NAME_RE.fullmatch(doc["name"]):  # fullmatch: "$" would let a trailing newline through
        raise where("name", f"{doc['name']!r} cannot name a run folder; use letters, digits, '_', '-' or '.'")
    if doc["seed"] < 0:
        raise where("seed", f"expected a non-negative integer, got {doc['seed']}")

    if catalog is None:
        from surgapp.plugin.discovery import discover
        catalog = discover(only=[doc["plugin"]])
    try:
        plugin = catalog.get(doc["plugin"])()
    except ConfigError as exc:
        raise where("plugin", str(exc)) from None

    notes: list[str] = []
    devices = _validate_devices(where, doc.get("devices", {}), plugin, switched, notes)
    output = _validate_output(where, doc.get("output", {}))
    registry = _validate_registry(where, doc.get("registry", {}), path)
    try:
        params = plugin.validate(doc.get("params", {}))
    except ConfigError as exc:
        msg = str(exc)
        key, _, rest = msg.partition(": ")
        raise (where(key, rest) if key.startswith("params.") else where("params", msg)) from None
    except (ValueError, TypeError, KeyError) as exc:  # a plugin validator that raised the wrong type
        raise where("params", f"plugin {plugin.name!r} rejected the parameters: {type(exc).__name__}: {exc}") from None
    return SessionConfig(name=doc["name"], plugin=doc["plugin"], seed=doc["seed"],
                         description=doc.get("description", ""), devices=devices, sim=doc.get("sim"),
                         params=params, output=output, path=path, allow_motion=doc.get("allow_motion", False),
                         overrides=overrides, registry=registry, notes=tuple(notes))


def _validate_devices(where: _Where, devices: dict, plugin: Any, switched: set[str] = frozenset(),
                      notes: list[str] | None = None) -> dict[str, dict]:
    from surgapp.devices.factory import backend_names
    roles = {r.role: r for r in plugin.devices}
    for role, table in devices.items():
        key = f"devices.{role}"
        if role not in roles:
            raise where(key, f"plugin {plugin.name!r} has no device role {role!r}{nearest(role, list(roles))}; "
                             f"its roles: {', '.join(roles) or 'none'}")
        _check_type(where, key, table, dict)
        kind = roles[role].kind
        valid = backend_names(kind)
        if "backend" not in table:
            raise where(key + ".backend", f"missing; valid {kind} backends: {', '.join(valid)}")
        backend = table["backend"]
        _check_type(where, key + ".backend", backend, str)
        if backend not in valid:
            raise where(key + ".backend", f"unknown {kind} backend {backend!r}{nearest(backend, valid)}; "
                                          f"valid: {', '.join(valid)}")
        if role in switched:
            devices[role] = _drop_foreign_keys(where, role, kind, table, notes if notes is not None else [])
    for role in roles.values():
        if not role.optional and role.role not in devices:
            from surgapp.devices.factory import backend_names as names
            raise where(f"devices.{role.role}",
                        f"missing; plugin {plugin.name!r} needs a {role.kind} here: add a [devices.{role.role}] "
                        f"table with backend = one of {', '.join(names(role.kind))}")
    return {role: dict(table) for role, table in devices.items()}


def _drop_foreign_keys(where: _Where, role: str, kind: str, table: dict, notes: list[str]) -> dict:
    """The table without the session file's keys that the backend --set switched to does not take (keys given
    with --set are kept: the backend then names a wrong one)."""
    from surgapp.devices.factory import backend_params
    backend = table["backend"]
    takes = backend_params(kind, backend)
    if takes is None:
        return table
    foreign = [k for k in table if k != "backend" and k not in takes and f"devices.{role}.{k}" not in where.set_keys]
    if foreign:
        one = len(foreign) == 1
        notes.append(f"devices.{role}: --set backend = {backend!r}; the session file's {', '.join(foreign)} "
                     f"{'is' if one else 'are'} not {backend} parameters and {'was' if one else 'were'} dropped")
    return {k: v for k, v in table.items() if k not in foreign}


def _validate_registry(where: _Where, registry: dict, path: Path | None) -> dict:
    """``[registry] load = ["calib.json", ...]``: frames files (``FrameRegistry.save``, e.g. a hand-eye result)
    loaded into the run's registry before the plugin runs.  Each is read and checked here; relative paths are
    taken from the working directory, then from the session file's folder."""
    from surgapp.frames import FrameFileError, read_frames_file
    for key, value in registry.items():
        if key not in _REGISTRY_KEYS:
            raise where(f"registry.{key}", f"unknown key{nearest(key, list(_REGISTRY_KEYS))}; "
                                           f"valid: {', '.join(_REGISTRY_KEYS)}")
        _check_type(where, f"registry.{key}", value, _REGISTRY_KEYS[key])
    files = []
    for i, item in enumerate(registry.get("load", [])):
        if not isinstance(item, str) or not item.strip():
            raise where("registry.load", f"item {i}: expected the path of a frames file (JSON written by "
                                         f"registry.save), got {item!r}")
        p = Path(item).expanduser()
        if not p.is_absolute() and not p.exists() and path is not None and (path.parent / p).exists():
            p = path.parent / p
        try:
            read_frames_file(p)
        except FrameFileError as exc:
            raise where("registry.load", f"item {i}: {exc}") from None
        files.append(str(p.resolve()))
    return {"load": files} if files else {}


def _validate_output(where: _Where, output: dict) -> dict:
    for key, value in output.items():
        if key not in _OUTPUT_KEYS:
            raise where(f"output.{key}", f"unknown key{nearest(key, list(_OUTPUT_KEYS))}; "
                                         f"valid: {', '.join(_OUTPUT_KEYS)}")
        _check_type(where, f"output.{key}", value, _OUTPUT_KEYS[key])
    if output.get("ar_every", 1) < 1:
        raise where("output.ar_every", f"expected an integer >= 1, got {output['ar_every']}")
    return dict(output)
