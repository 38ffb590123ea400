"""The model registry: which GGUF files controlagent knows, where they are, whether they are intact.

The shipped registry (``models/registry.toml``, installed as the package
``controlagent.registry``) lists the embedded default model and optional ones; the user
registry (``models.toml`` in :func:`controlagent.catalog.config.config_dir`) adds the user's own
GGUF files and LoRA adapters and is merged over it by name.

Every file is checked against its registry sha256 before first use. Hashing a 100 MB
file takes a while, so a successful check is remembered in ``verified.json`` in the cache
folder, keyed by path, size and modification time: touching or replacing the file makes
it be hashed again (:mod:`controlagent.catalog.file_checks`).
"""

from __future__ import annotations

import hashlib
import importlib.resources
import importlib.util
import json
import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from controlagent import protocols
from controlagent.catalog.config import cache_dir, config_dir, read_settings_text
from controlagent.errors import ModelError
from controlagent.catalog.file_checks import BLOCK, check_gguf, file_sha256, gguf_kind, remember, remembered, sha256_file, verify_file

SHIPPED_REGISTRY = "registry.toml"
USER_REGISTRY = "models.toml"
KINDS = ("model", "adapter")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")

logger = logging.getLogger("controlagent.catalog.models")


@dataclass(frozen=True)
class ModelEntry:
    """One registry entry: a GGUF model or LoRA adapter and where to find it."""

    name: str
    kind: str
    file: str
    source: str
    sha256: str
    size: int
    chat_template: str | None = None
    stop: tuple[str, ...] = ()
    context_length: int | None = None
    base: str | None = None
    description: str = ""
    license: str = ""
    licence_note: str = ""
    licence_file: str | None = None
    install: str | None = None
    parts: tuple[str, ...] = ()
    origin: str = "shipped"

    @property
    def source_kind(self) -> str:
        """``package``, ``chunks`` or ``path``."""
        return self.source.partition(":")[0]


@dataclass(frozen=True)
class Registry:
    """The merged registry: entries by name and the default model name."""

    entries: dict[str, ModelEntry]
    default: str
    user_file: Path = field(default_factory=lambda: config_dir() / USER_REGISTRY)
    default_adapter: str | None = None  # loaded on its base model when no adapter is named
    paper_adapter: str | None = None  # the same for the paper protocol (docs/protocols.md)

    def get(self, name: str) -> ModelEntry:
        """The entry called `name`; a :class:`ModelError` naming the known ones otherwise."""
        try:
            return self.entries[name]
        except KeyError:
            raise ModelError(f"unknown model {name!r}; known: {', '.join(sorted(self.entries))}") from None

    def shipped_adapter(self, protocol: str) -> str | None:
        """The adapter the registry ships for ``protocol`` (its :attr:`Protocol.adapter_key` field), if any."""
        return getattr(self, protocols.get(protocol).adapter_key)


@dataclass(frozen=True)
class ResolvedModel:
    """A model file ready to load: verified path plus what the loader needs to know."""

    name: str
    path: Path
    chat_template: str | None
    stop: tuple[str, ...] = ()
    context_length: int | None = None
    kind: str = "model"
    base: str | None = None
    sha256: str | None = None


def load_registry(user_file: str | Path | None = None) -> Registry:
    """Read the shipped registry and merge the user registry over it.

    Parameters
    ----------
    user_file
        The user registry; None means ``models.toml`` in the config folder. A missing
        user file is fine.
    """
    shipped_text = importlib.resources.files("controlagent.registry").joinpath(SHIPPED_REGISTRY).read_text("utf-8")
    shipped = _parse_registry(shipped_text, "shipped registry", origin="shipped")
    user_path = Path(user_file) if user_file is not None else config_dir() / USER_REGISTRY
    entries, default = dict(shipped[0]), shipped[1]
    default_adapter = _default_adapter(shipped_text, "shipped registry")
    paper_adapter = _default_adapter(shipped_text, "shipped registry", key="paper_adapter")
    if user_path.exists():
        text = read_settings_text(user_path, "user registry", ModelError)
        user_entries, user_default = _parse_registry(text, str(user_path), origin="user")
        entries.update(user_entries)
        default = user_default or default
        default_adapter = _default_adapter(text, str(user_path), default_adapter)
        paper_adapter = _default_adapter(text, str(user_path), paper_adapter, key="paper_adapter")
    if default not in entries:
        raise ModelError(f"default model {default!r} is not in the registry")
    for key, name in (("default_adapter", default_adapter), ("paper_adapter", paper_adapter)):
        entry = entries.get(name) if name is not None else None
        if name is not None and (entry is None or entry.kind != "adapter"):
            raise ModelError(f"{key} {name!r} is not an adapter of the registry")
    return Registry(entries, default, user_path, default_adapter, paper_adapter)


def chosen_adapter(adapter: str | Path | None, model: str, registry: Registry,
                   protocol: str = protocols.DEFAULT.name) -> str | Path | None:
    """The adapter a llama.cpp model runs with: the one named, else the registry's default
    adapter for the protocol (``default_adapter``, or ``paper_adapter`` for the paper
    protocol) when its base is ``model``; ``"none"`` (any case) means the bare model."""
    if adapter is None:
        name = registry.shipped_adapter(protocol)
        return name if name is not None and registry.entries[name].base == model else None
    return None if str(adapter).lower() == "none" else adapter


def _default_adapter(text: str, where: str, current: str | None = None, key: str = "default_adapter") -> str | None:
    """A default-adapter key of a registry file (``""`` turns a shipped one off)."""
    try:
        value = tomllib.loads(text).get(key, current)
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(f"{where}: invalid TOML: {exc}") from None
    if value is not None and not isinstance(value, str):
        raise ModelError(f"{where}: {key} must be an adapter name")
    return value or None


def _parse_registry(text: str, where: str, *, origin: str) -> tuple[dict[str, ModelEntry], str | None]:
    """Parse registry TOML into entries; errors name the file and entry."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(f"{where}: invalid TOML: {exc}") from None
    entries = {}
    tables = data.get("models", {})
    if not isinstance(tables, dict):
        raise ModelError(f"{where}: models must be a table of [models.NAME] tables")
    for name, table in tables.items():
        if not isinstance(table, dict):
            raise ModelError(f"{where}: models.{name} must be a table")
        entries[name] = _entry(name, table, f"{where}: [models.{name}]", origin)
    default = data.get("default")
    if default is not None and not isinstance(default, str):
        raise ModelError(f"{where}: default must be a model name")
    return entries, default


def _entry(name: str, table: dict[str, Any], where: str, origin: str) -> ModelEntry:
    """Build a :class:`ModelEntry` from one TOML table, checking fields."""
    known = set(ModelEntry.__dataclass_fields__) - {"name", "origin"}
    unknown = set(table) - known
    if unknown:
        raise ModelError(f"{where}: unknown field(s) {', '.join(sorted(unknown))}")
    missing = [key for key in ("kind", "file", "source", "sha256", "size") if key not in table]
    if missing:
        raise ModelError(f"{where}: missing field(s) {', '.join(missing)}")
    for key, value in table.items():
        kind = _FIELD_TYPES.get(key, "text")
        ok = (isinstance(value, str) if kind == "text" else
              isinstance(value, int) and not isinstance(value, bool) if kind == "count" else
              isinstance(value, list) and all(isinstance(item, str) for item in value))
        if not ok:
            what = {"text": "a string", "count": "a whole number", "list": "a list of strings"}[kind]
            raise ModelError(f"{where}: {key} must be {what}, not {type(value).__name__}")
    if table.get("context_length") is not None and table["context_length"] < 1:
        raise ModelError(f"{where}: context_length must be positive")
    _check_locations(table, where)
    if not isinstance(table["size"], int) or table["size"] < 0:
        raise ModelError(f"{where}: size must be a byte count")
    if table["kind"] not in KINDS:
        raise ModelError(f"{where}: kind must be one of {KINDS}")
    if table["kind"] == "adapter" and not table.get("base"):
        raise ModelError(f"{where}: an adapter needs a 'base' model")
    if not re.fullmatch(r"[0-9a-f]{64}", str(table["sha256"])):
        raise ModelError(f"{where}: sha256 must be 64 lowercase hex digits")
    if table["source"].partition(":")[0] not in ("package", "chunks", "path"):
        raise ModelError(f"{where}: source must start with package:, chunks: or path:")
    if table["source"].startswith("chunks:") and not table.get("parts"):
        raise ModelError(f"{where}: a chunks: source needs 'parts'")
    values = dict(table, stop=tuple(table.get("stop", ())), parts=tuple(table.get("parts", ())))
    return ModelEntry(name=name, origin=origin, **values)


#: The type of each registry field that is not a string.
_FIELD_TYPES = {"size": "count", "context_length": "count", "stop": "list", "parts": "list"}


def _relative_inside(text: str) -> bool:
    """Whether `text` is a relative path that stays inside the folder it is joined to."""
    if not text or "\x00" in text:
        return False
    path = Path(text)
    return not path.is_absolute() and ".." not in path.parts and not text.startswith("~")


def _check_locations(table: dict[str, Any], where: str) -> None:
    """Refuse file names and package locators of an entry that point outside their folders."""
    source_kind, _, rest = table["source"].partition(":")
    if source_kind == "chunks" and not (_relative_inside(table["file"]) and len(Path(table["file"]).parts) == 1):
        raise ModelError(f"{where}: file {table['file']!r} of a chunks: source must be a plain file name; it is "
                         "assembled into the cache folder and nowhere else")
    locators = [rest] if source_kind == "package" else []
    locators += [part.removeprefix("package:") for part in table.get("parts", ())]
    if table.get("licence_file"):
        locators.append(table["licence_file"].removeprefix("package:"))
    for locator in locators:
        module, _, relative = locator.partition("/")
        if not module or not _relative_inside(relative):
            raise ModelError(f"{where}: {locator!r} must be PACKAGE/RELATIVE/PATH inside the package")
    for part in table.get("parts", ()):
        if not part.startswith("package:"):
            raise ModelError(f"{where}: part {part!r} must be a package: location")
    template = table.get("chat_template")
    if template not in (None, "gguf") and not Path(template).expanduser().is_absolute() \
            and not _relative_inside(template):
        raise ModelError(f"{where}: chat_template {template!r} must be a shipped file name or an absolute path")


def _inside(path: Path, folder: Path) -> bool:
    """Whether `path`, with every symlink resolved, lies inside `folder`."""
    try:
        return path.resolve().is_relative_to(folder.resolve())
    except (OSError, RuntimeError):
        return False


def cache_model_path(entry: ModelEntry) -> Path:
    """Where a chunked model is assembled: ``models/FILE`` in the cache folder, checked to stay there."""
    folder = cache_dir() / "models"
    target = folder / entry.file
    if not _relative_inside(entry.file) or len(Path(entry.file).parts) != 1 or not _inside(target, folder):
        raise ModelError(f"model {entry.name!r}: its file {entry.file!r} would be outside the cache folder "
                         f"{folder}; refusing to use it")
    return target


def package_file(locator: str) -> Path | None:
    """Path of ``MODULE/relative/path`` inside an installed package, or None if not installed.

    The package is found with :func:`importlib.util.find_spec` and never imported (the
    embedded model's package imports heavy plugin machinery on import).
    """
    module, _, relative = locator.partition("/")
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = Path(next(iter(spec.submodule_search_locations)))
    if not _relative_inside(relative) or not _inside(folder / relative, folder):
        raise ModelError(f"{locator!r} points outside its package folder {folder}")
    return folder / relative


def locate(entry: ModelEntry) -> Path | None:
    """Where `entry`'s file is or will be assembled; None when its package is missing."""
    kind, _, rest = entry.source.partition(":")
    if kind == "package":
        return package_file(rest)
    if kind == "chunks":
        return cache_model_path(entry)
    return Path(rest).expanduser()


def status(entry: ModelEntry) -> str:
    """A one-word state for listings, without hashing anything.

    ``verified`` (hash checked and file unchanged since, by size, mtime and ctime; loading
    hashes the file again once per process all the same), ``present`` (not yet checked),
    ``assemble`` (chunks installed, assembled on first use), ``missing`` (file or
    package absent) or ``changed`` (size differs from the registry).
    """
    try:
        path = locate(entry)
    except ModelError:
        return "refused"
    if path is not None and path.is_file():
        if path.stat().st_size != entry.size:
            return "changed"
        return "verified" if remembered(path, entry.sha256) else "present"
    if entry.source_kind == "chunks" and all(package_file(p.removeprefix("package:")) for p in entry.parts):
        return "assemble"
    return "missing"


def ensure_file(entry: ModelEntry, *, force: bool = False) -> Path:
    """Return `entry`'s verified file, assembling it from chunks first when needed.

    Parameters
    ----------
    entry
        The registry entry.
    force
        Hash the file even when an earlier check of the unchanged file is remembered.

    Raises
    ------
    ModelError
        When the file or its package is missing, or its size or sha256 does not match
        (a damaged cache copy of a chunked model is rebuilt instead).
    """
    if entry.source_kind == "chunks":
        return _assembled(entry, force=force)
    path = locate(entry)
    if path is None or not path.is_file():
        hint = f" ({entry.install})" if entry.install else ""
        raise ModelError(f"model {entry.name!r}: file not found at {path or entry.source}{hint}")
    verify_file(path, entry.sha256, entry.size, label=entry.name, force=force)
    return path


def _assembled(entry: ModelEntry, *, force: bool) -> Path:
    """The verified cache copy of a chunked model, rebuilt from its chunks when absent or damaged."""
    target = cache_model_path(entry)
    if target.is_file():
        try:
            verify_file(target, entry.sha256, entry.size, label=entry.name, force=force)
            return target
        except ModelError as exc:
            logger.warning("%s; rebuilding it from the chunk packages", exc)
            if target.is_symlink() or not _inside(target, cache_dir()):  # never delete outside the cache
                raise ModelError(f"model {entry.name!r}: {target} is not a file of the cache folder; "
                                 "refusing to replace it") from None
            target.unlink()
    return _assemble(entry)


def _assemble(entry: ModelEntry) -> Path:
    """Concatenate `entry`'s chunk files into the cache, checking the sha256 as it writes."""
    sources = [package_file(part.removeprefix("package:")) for part in entry.parts]
    if any(source is None or not source.is_file() for source in sources):
        hint = entry.install or f"install the package providing {entry.source.partition(':')[2]}"
        raise ModelError(f"model {entry.name!r} is not installed: its chunk packages are missing ({hint})")
    target = cache_model_path(entry)
    target.parent.mkdir(parents=True, exist_ok=True)
    temporary = target.with_name(f"{target.name}.{os.getpid()}.partial")
    digest = hashlib.sha256()
    try:
        with temporary.open("wb") as out:
            for source in sources:
                with source.open("rb") as handle:  # type: ignore[union-attr]
                    while block := handle.read(BLOCK):
                        digest.update(block)
                        out.write(block)
        if digest.hexdigest() != entry.sha256:
            raise ModelError(
                f"model {entry.name!r}: the assembled file's sha256 is {digest.hexdigest()}, "
                f"the registry expects {entry.sha256}; the chunk packages are corrupted"
            )
        os.replace(temporary, target)
    finally:
        temporary.unlink(missing_ok=True)
    remember(target, entry.sha256)
    return target


def resolve_model(name_or_path: str | Path | None, registry: Registry | None = None) -> ResolvedModel:
    """Turn a registry name or a GGUF path into a verified :class:`ResolvedModel`.

    Parameters
    ----------
    name_or_path
        A registry name, a path to a GGUF file, or None for the registry default.
    registry
        The registry to use; None loads it.
    """
    registry = registry or load_registry()
    key = registry.default if name_or_path is None else str(name_or_path)
    if key in registry.entries:
        entry = registry.entries[key]
        return ResolvedModel(
            name=entry.name,
            path=ensure_file(entry),
            chat_template=chat_template_text(entry),
            stop=entry.stop,
            context_length=entry.context_length,
            kind=entry.kind,
            base=entry.base,
            sha256=entry.sha256,
        )
    path = Path(key).expanduser()
    if path.is_file():
        check_gguf(path)
        path = path.resolve()
        for entry in registry.entries.values():
            located = locate(entry)
            if located is not None and located.is_file() and located.resolve() == path:
                return resolve_model(entry.name, registry)
        digest = file_sha256(path)
        logger.info("model file %s (not registered): sha256 %s", path, digest)
        return ResolvedModel(name=path.stem, path=path, chat_template=None, sha256=digest)
    raise ModelError(f"{key!r} is neither a registered model ({', '.join(sorted(registry.entries))}) nor a GGUF file")


def chat_template_text(entry: ModelEntry) -> str | None:
    """The Jinja chat template of `entry`, or None when the GGUF's own template is to be used."""
    if entry.chat_template in (None, "gguf"):
        return None
    candidate = Path(entry.chat_template).expanduser()
    if not candidate.is_absolute():
        shipped = importlib.resources.files("controlagent.registry").joinpath(entry.chat_template)
        if not _relative_inside(entry.chat_template) or not shipped.is_file():
            raise ModelError(f"model {entry.name!r}: chat template {entry.chat_template!r} is not shipped")
        return shipped.read_text("utf-8")
    return read_settings_text(candidate, f"chat template of model {entry.name!r}", ModelError)


def check_model_file(model: ResolvedModel) -> None:
    """Refuse a LoRA adapter given where a full model belongs, from its GGUF metadata."""
    if gguf_kind(model.path)[0] == "adapter":
        raise ModelError(f"{model.name!r} ({model.path}) is a LoRA adapter, not a model; pass it as the adapter "
                         "of its base model")


def check_adapter_file(adapter: ResolvedModel, base: ResolvedModel | None) -> None:
    """Refuse an adapter file that is not a LoRA GGUF for `base`, before llama.cpp loads it.

    The GGUF metadata must say ``general.type = "adapter"`` (``adapter.type = "lora"``), and
    its ``general.architecture`` must be the base model's.
    """
    kind, architecture = gguf_kind(adapter.path)
    if kind != "adapter":
        raise ModelError(f"{adapter.name!r} ({adapter.path}) is a full model, not a LoRA adapter "
                         "(its GGUF metadata has no adapter type)")
    if base is None:
        return
    base_architecture = gguf_kind(base.path)[1]
    if architecture and base_architecture and architecture != base_architecture:
        raise ModelError(f"adapter {adapter.name!r} is for a {architecture!r} model, but {base.name!r} is a "
                         f"{base_architecture!r} model")


def add_model(
    name: str,
    path: str | Path,
    *,
    chat_template: str | Path | None = None,
    adapter_for: str | None = None,
    replace: bool = False,
    registry: Registry | None = None,
) -> ModelEntry:
    """Register a user GGUF model or LoRA adapter in the user registry file.

    The file is hashed now; later use refuses it if it changes.

    Parameters
    ----------
    name
        Registry name (letters, digits, ``.``, ``_``, ``-``).
    path
        The GGUF file.
    chat_template
        A Jinja chat template file, for GGUF files that carry none.
    adapter_for
        Registers a LoRA adapter for this registered base model instead of a model.
    replace
        Allow overwriting an existing user entry of the same name.
    """
    registry = registry or load_registry()
    if not _NAME.match(name):
        raise ModelError(f"invalid model name {name!r}: use letters, digits, '.', '_' and '-'")
    existing = registry.entries.get(name)
    if existing is not None and (existing.origin == "shipped" or not replace):
        why = "is a shipped model" if existing.origin == "shipped" else "exists (use --replace)"
        raise ModelError(f"model name {name!r} {why}")
    file = Path(path).expanduser()
    if not file.is_file():
        raise ModelError(f"no such file: {file}")
    check_gguf(file)
    kind, architecture = gguf_kind(file)
    if adapter_for is not None:
        base = registry.get(adapter_for)
        if base.kind != "model":
            raise ModelError(f"{adapter_for!r} is an adapter, not a base model")
        if kind != "adapter":
            raise ModelError(f"{file} is a full model, not a LoRA adapter (its GGUF metadata has no adapter type)")
        located = locate(base)
        base_architecture = gguf_kind(located)[1] if located is not None and located.is_file() else None
        if architecture and base_architecture and architecture != base_architecture:
            raise ModelError(f"{file} is an adapter for a {architecture!r} model, but {adapter_for!r} is a "
                             f"{base_architecture!r} model")
    elif kind == "adapter":
        raise ModelError(f"{file} is a LoRA adapter; register it with --adapter-for BASE")
    template = None
    if chat_template is not None:
        template_file = Path(chat_template).expanduser()
        if not template_file.is_file() or not read_settings_text(template_file, "chat template", ModelError).strip():
            raise ModelError(f"chat template {template_file} is missing or empty")
        template = str(template_file.resolve())
    file = file.resolve()
    digest = sha256_file(file)
    entry = ModelEntry(
        name=name,
        kind="adapter" if adapter_for else "model",
        file=file.name,
        source=f"path:{file}",
        sha256=digest,
        size=file.stat().st_size,
        chat_template=template,
        base=adapter_for,
        origin="user",
    )
    _write_user_entry(registry.user_file, entry)
    remember(file, digest)
    return entry


def _write_user_entry(user_file: Path, entry: ModelEntry) -> None:
    """Add or replace `entry` in the user registry file, keeping the other entries."""
    data: dict[str, Any] = {}
    if user_file.exists():
        data = tomllib.loads(user_file.read_text("utf-8"))
    table = {
        key: value
        for key, value in (
            ("kind", entry.kind),
            ("file", entry.file),
            ("source", entry.source),
            ("sha256", entry.sha256),
            ("size", entry.size),
            ("chat_template", entry.chat_template),
            ("base", entry.base),
        )
        if value is not None
    }
    data.setdefault("models", {})[entry.name] = table
    user_file.parent.mkdir(parents=True, exist_ok=True)
    temporary = user_file.with_name(f"{user_file.name}.{os.getpid()}.tmp")
    temporary.write_text(dump_toml(data), "utf-8")
    os.replace(temporary, user_file)


def dump_toml(data: dict[str, Any]) -> str:
    """Write the registry's TOML shape: top-level scalars, then ``[models.NAME]`` tables.

    Values may be strings, integers, floats, booleans or lists of those; that is all a
    registry holds, so a general TOML writer is not needed.
    """
    lines = ["# controlagent user model registry (written by `controlagent models add`)."]
    lines += [f"{key} = {_toml_value(value)}" for key, value in data.items() if not isinstance(value, dict)]
    for name, table in data.get("models", {}).items():
        lines += ["", f"[models.{_toml_key(name)}]"]
        lines += [f"{_toml_key(key)} = {_toml_value(value)}" for key, value in table.items()]
    return "\n".join(lines) + "\n"


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(item) for item in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to the registry")
